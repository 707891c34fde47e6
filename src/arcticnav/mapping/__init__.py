"""arcticnav.mapping"""
