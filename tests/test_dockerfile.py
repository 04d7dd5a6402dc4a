"""The Dockerfile is built and its image answers: podman builds it from a local Debian bookworm base
(made by mmdebstrap: this machine reaches no image registry), and the built image's filesystem runs
`vpr serve` as the image's user on a mounted index (this machine cannot run containers: crun cannot set
the rlimits, so the image is entered with chroot), which answers /healthz and a query.

Needs podman and mmdebstrap (Debian packages) and root; skipped with the reason otherwise. The base image
is kept (localhost/vpr-base:bookworm) between runs; the host's CA bundle is copied into it, so pip in the
build trusts what the host trusts."""

import json
import os
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

from tests.helpers import query_paths

ROOT = Path(__file__).resolve().parents[1]
BASE = "localhost/vpr-base:bookworm"
IMAGE = "localhost/vpr:test"
CHROOT = shutil.which("chroot") or "/usr/sbin/chroot"

pytestmark = pytest.mark.skipif(
    shutil.which("podman") is None or shutil.which("mmdebstrap") is None or os.geteuid() != 0,
    reason="needs podman and mmdebstrap (apt install podman mmdebstrap) and root to build and enter the image",
)


def _run(*cmd, timeout=1800, check=True, **kw) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False, **kw)
    if check and out.returncode != 0:
        raise AssertionError(f"{' '.join(cmd[:3])} failed ({out.returncode}): {out.stderr[-3000:]}")
    return out


def _base_image(tmp: Path) -> None:
    if _run("podman", "image", "exists", BASE, check=False).returncode == 0:
        return
    tar = tmp / "base.tar"
    hook = 'cp /etc/ssl/certs/ca-certificates.crt "$1/etc/ssl/certs/host-ca-bundle.crt"'
    include = "python3,python3-pip,python3-venv,ca-certificates"
    _run(
        "mmdebstrap",
        "--variant=apt",
        f"--include={include}",
        f"--customize-hook={hook}",
        "bookworm",
        str(tar),
    )
    env = ["ENV PIP_BREAK_SYSTEM_PACKAGES=1", "ENV PIP_CERT=/etc/ssl/certs/host-ca-bundle.crt"]
    _run("podman", "import", *(f"--change={e}" for e in env), str(tar), BASE)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_dockerfile_builds_and_its_image_serves_a_query(city_index, city, tmp_path):
    import httpx

    _base_image(tmp_path)
    t0 = time.monotonic()
    _run(
        "podman",
        "build",
        "--isolation=chroot",
        "--network=host",
        f"--build-arg=BASE={BASE}",
        "-t",
        IMAGE,
        str(ROOT),
    )
    build_s = time.monotonic() - t0
    size = json.loads(_run("podman", "image", "inspect", IMAGE).stdout)[0]["Size"]
    cid = _run("podman", "create", IMAGE).stdout.strip()
    mnt = Path(_run("podman", "mount", cid).stdout.strip())
    mounted, server = [], None
    try:
        shutil.copytree(city_index, mnt / "index")
        _run(CHROOT, str(mnt), "chown", "-R", "vpr:vpr", "/index")
        for fs in ("proc", "sys", "dev"):
            _run("mount", "--bind", f"/{fs}", str(mnt / fs))
            mounted.append(mnt / fs)
        port = _free_port()
        env = {"PATH": "/usr/local/bin:/usr/bin:/bin", "HOME": "/home/vpr", "VPR_INDEX": "/index"}
        server = subprocess.Popen(
            [CHROOT, "--userspec=vpr:vpr", str(mnt), "vpr", "serve", "/index", "--port", str(port)],
            env=env,
            cwd="/",
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        url = f"http://127.0.0.1:{port}"
        for _ in range(240):
            try:
                if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert server.poll() is None, server.stdout.read()[-3000:]
            time.sleep(0.5)
        assert httpx.get(url + "/healthz").json() == {"status": "ok"}
        r = httpx.post(
            url + "/v1/query", files={"image": ("q.jpg", query_paths(city)[6].read_bytes())}, timeout=120
        )
        assert r.status_code == 200, r.text
        assert r.json()["matches"][0]["id"] == 6
        print(f"image built in {build_s:.0f} s, {size / 1e6:.0f} MB")  # for the notes (pytest -s)
    finally:
        if server is not None:
            server.terminate()
            server.wait(30)
        for m in reversed(mounted):
            _run("umount", str(m), check=False)
        _run("podman", "umount", cid, check=False)
        _run("podman", "rm", "-f", cid, check=False)
