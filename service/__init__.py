"""The HTTP retrieval service (FastAPI): `vpr serve INDEX`."""
