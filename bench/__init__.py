import vpr  # noqa: F401 - its thread settings (vpr/__init__.py) before numpy and faiss load
