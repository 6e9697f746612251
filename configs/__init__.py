"""Configuration files (ml_collections ConfigDicts with `get_config()`)."""
