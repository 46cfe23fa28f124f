"""The DSPP humans HTTP service (FastAPI)."""
