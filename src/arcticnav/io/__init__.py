"""arcticnav.io"""
