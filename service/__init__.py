"""The HTTP retrieval service (FastAPI): `vpr serve INDEX`."""

import os

# a service process is vpr's own: its thread pools sleep at once after their work (see vpr.cli)
os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
