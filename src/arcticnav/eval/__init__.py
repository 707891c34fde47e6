"""arcticnav.eval"""
