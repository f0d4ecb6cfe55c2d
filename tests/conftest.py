"""pytest set-up for the suite; the Taichi environment (no banner, no version check) is set by
soil_dem itself when it is imported (soil_dem/__init__.py)."""
