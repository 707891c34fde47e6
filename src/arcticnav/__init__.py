"""arcticnav: vision-based navigation for low-cost glacier rovers (Williams 2011) and its simulator."""

__version__ = "0.1.0"
