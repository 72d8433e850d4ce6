"""RWARE through the reference ``rware`` package."""
