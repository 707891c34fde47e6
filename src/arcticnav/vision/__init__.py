"""arcticnav.vision"""
