"""Safety-filter methods, one file each, all with the same step interface (base.py)."""
