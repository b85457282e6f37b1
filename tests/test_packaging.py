"""What the Docker image does, without Docker: build the wheel, install it non-editably into a fresh
venv, and run `beamtune db upgrade` and `beamtune serve` from there (not from this checkout)."""

from __future__ import annotations

import os
import shutil
import site
import socket
import subprocess
import sys
import sysconfig
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _source_copy(dest: Path) -> Path:
    """The files git would ship (tracked, plus new ones not ignored), so the build sees no local leftovers."""
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=ROOT,
                            capture_output=True, check=True).stdout.split(b"\0")
    for name in filter(None, listed):
        source = ROOT / name.decode()
        if source.is_file():
            target = dest / name.decode()
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    return dest


@pytest.mark.slow
def test_wheel_installs_and_serves_without_the_checkout(tmp_path: Path) -> None:
    src = _source_copy(tmp_path / "src")
    wheels = tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
                    "-w", str(wheels), str(src)], check=True, timeout=300, cwd=tmp_path)
    (wheel,) = wheels.glob("beamtune-*.whl")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    purelib = Path(subprocess.run([str(venv / "bin" / "python"), "-c",
                                   "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                  capture_output=True, text=True, check=True).stdout.strip())
    # The dependencies come from this interpreter's site-packages (offline, fast); a .pth line adds the
    # directory without running its .pth files, so an editable install of the checkout stays out.
    deps = [p for p in {sysconfig.get_paths()["purelib"], *site.getsitepackages()} if Path(p).is_dir()]
    (purelib / "zz_beamtune_test_deps.pth").write_text("\n".join(deps) + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "--no-deps",
                    "--no-index", "-q", str(wheel)], check=True, timeout=300)

    work = tmp_path / "elsewhere"  # not the checkout: nothing may be found through the working directory
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_") and k != "PYTHONPATH"}
    env.update(BEAMTUNE_DATABASE_URL=f"sqlite:///{work / 'beamtune.db'}", OMP_NUM_THREADS="1")
    beamtune = str(venv / "bin" / "beamtune")
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import service; print(service.__file__)"],
                           cwd=work, env=env, capture_output=True, text=True, check=True).stdout.strip()
    assert where.startswith(str(purelib)), where  # the installed copy, not the checkout

    upgraded = subprocess.run([beamtune, "db", "upgrade"], cwd=work, env=env, capture_output=True, text=True,
                              timeout=120)
    assert upgraded.returncode == 0, upgraded.stderr
    assert "database at revision" in upgraded.stdout and "(head " in upgraded.stdout
    current = subprocess.run([beamtune, "db", "current"], cwd=work, env=env, capture_output=True, text=True,
                             timeout=120)
    assert current.returncode == 0 and "up to date" in current.stdout, current.stdout + current.stderr

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    server = subprocess.Popen([beamtune, "serve", "--port", str(port)], cwd=work, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True)
    try:
        assert server.stderr is not None
        line = server.stderr.readline()
        assert f"API ready at http://127.0.0.1:{port}" in line, line
        assert httpx.get(f"http://127.0.0.1:{port}/health", timeout=10).status_code == 200
        page = httpx.get(f"http://127.0.0.1:{port}/", timeout=10)
        assert page.status_code == 200 and "<html" in page.text.lower()  # the web page ships in the wheel too
    finally:
        server.terminate()
        try:
            server.wait(20)
        except subprocess.TimeoutExpired:
            server.kill()
