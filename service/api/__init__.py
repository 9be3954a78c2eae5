"""The REST front door: a FastAPI app over the engine (``create_app``), thin handlers only."""
