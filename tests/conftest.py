"""Test-wide settings: property-based tests draw the same examples on every run (all randomness seeded)."""
from hypothesis import settings

settings.register_profile("mifly", derandomize=True, print_blob=True)
settings.load_profile("mifly")
