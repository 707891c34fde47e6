"""arcticnav.control"""
