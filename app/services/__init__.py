"""Orchestration without FastAPI: ingest -> safety -> model -> controller -> safety -> store -> publish."""
