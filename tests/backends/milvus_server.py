"""A Milvus 2.3 standalone server (the `milvus` wheel's embedded one) on a fixed loopback port, for the
tests: `python -m tests.backends.milvus_server DIR PORT` prints `ready` once a client can connect and
runs until it is killed (kill its process group: the server binary is a child)."""

from __future__ import annotations

import logging
import socket
import sys
import time


def _bind(self, port: int):
    """The wheel's port check, with SO_REUSEADDR: a port a killed server left in TIME_WAIT is taken
    again at once (the server itself binds the same way), so a restart keeps its address."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind(("127.0.0.1", port))
        sock.listen()
        return sock
    except OSError:
        sock.close()
        return None


def main() -> None:
    import milvus
    from pymilvus import MilvusClient

    base, port = sys.argv[1], int(sys.argv[2])
    milvus.MilvusServerConfig.try_bind_port = _bind
    server = milvus.MilvusServer()
    server.set_base_dir(base)
    server.config.configs["proxy_port"] = port  # exactly this port (set() would only be a first try)
    server.start()
    logging.disable(logging.CRITICAL)
    deadline = time.monotonic() + 60
    while True:  # healthz answers before the proxy accepts clients
        try:
            MilvusClient(uri=f"http://127.0.0.1:{port}", timeout=5, dedicated=True).close()
            break
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    print("ready", flush=True)
    server.wait()


if __name__ == "__main__":
    main()
