"""arcticnav.localization"""
