"""arcticnav.sim"""
