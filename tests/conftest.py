"""Suite-wide: this directory is on sys.path (pytest puts a rootless conftest's folder there),
so every test module can import the shared helpers beside it (waiting.py)."""
