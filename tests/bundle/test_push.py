"""tilegen push: local destinations, resume after an interruption, the old map kept usable, and ssh (rsync)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.bundle.bundlekit import tilegen
from tilegen.push import PushError, push
from tilegen.verify import verify_bundle
from wildnav.mapformat import SUMS_NAME


class CutError(Exception):
    """Stands for the link dropping (or the process being killed) after some members."""


def _cut_after(n: int):  # type: ignore[no-untyped-def]
    seen = []

    def hook(member):  # type: ignore[no-untyped-def]
        seen.append(member.name)
        if len(seen) >= n:
            raise CutError(member.name)

    return hook


def _ok(dest: Path) -> None:
    info, problems = verify_bundle(dest)
    assert info is not None and not problems, problems


def test_push_to_a_local_folder(built_map: Path, tmp_path: Path) -> None:
    dest = tmp_path / "sdcard" / "maps" / "field"
    res = tilegen("push", built_map, dest, "--extractor", "sift")
    assert res.exit_code == 0 and "verified" in res.output, res.output
    _ok(dest)
    assert tilegen("verify", dest).exit_code == 0
    n = len((dest / SUMS_NAME).read_text().splitlines()) + 1
    again = push(built_map, str(dest), extractors=["sift"])  # nothing changed: nothing sent
    assert (again.members, again.sent, again.reused) == (n, 0, n)
    assert not list(dest.parent.glob(".field.*"))  # no staging or old folder left
    with_previews = push(built_map, str(dest), extractors=["sift"], tiles="preview")
    tiles = len(list((dest / "previews").glob("*.jpg")))
    assert tiles > 0 and with_previews.sent == tiles + 2  # the previews, bundle.json and SHA256SUMS
    _ok(dest)


def test_interrupted_push_keeps_the_old_map_and_resumes(built_map: Path, map_copy: Path, tmp_path: Path) -> None:
    dest = tmp_path / "drone" / "field"
    push(built_map, str(dest), extractors=["sift"])
    before = {p.relative_to(dest): p.read_bytes() for p in dest.rglob("*") if p.is_file()}
    # a new version of the map: another ATTRIBUTION text and previews, so several members change
    (map_copy / "ATTRIBUTION.txt").write_text("new imagery licence\n")
    with pytest.raises(CutError):
        push(map_copy, str(dest), extractors=["sift"], tiles="preview", on_member=_cut_after(6))
    after = {p.relative_to(dest): p.read_bytes() for p in dest.rglob("*") if p.is_file()}
    assert after == before  # the old map is untouched and still verifies
    _ok(dest)
    staged = dest.parent / ".field.push"
    assert staged.is_dir() and len([p for p in staged.rglob("*") if p.is_file()]) >= 5
    r = push(map_copy, str(dest), extractors=["sift"], tiles="preview")
    assert r.resumed >= 5 and r.sent + r.reused + r.resumed == r.members and r.verified
    _ok(dest)
    assert (dest / "ATTRIBUTION.txt").read_text() == "new imagery licence\n"
    assert not staged.exists()


def test_push_cut_during_the_swap_restores_the_old_map(built_map: Path, tmp_path: Path) -> None:
    dest = tmp_path / "drone" / "field"
    push(built_map, str(dest), extractors=["sift"])
    dest.rename(dest.with_name(".field.old"))  # as if killed between the two renames of the swap
    r = push(built_map, str(dest), extractors=["sift"])
    assert r.sent == 0 and r.reused == r.members  # the old map was put back first, then reused
    _ok(dest)


def test_push_killed_mid_transfer_then_resumed(built_map: Path, tmp_path: Path) -> None:
    """A real ``tilegen push`` process killed with SIGKILL part-way leaves the old map whole; a rerun finishes."""
    dest = tmp_path / "drone" / "field"
    push(built_map, str(dest), extractors=["sift"])
    before = sorted((p.relative_to(dest), p.stat().st_size) for p in dest.rglob("*") if p.is_file())
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.Popen([sys.executable, "-m", "tilegen", "-q", "push", str(built_map), str(dest),
                             "--extractor", "sift", "--tiles", "full"], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, preexec_fn=_die_with_parent)
    try:
        staged = dest.parent / ".field.push" / "tiles"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and proc.poll() is None and not (staged.is_dir() and any(staged.iterdir())):
            time.sleep(0.01)
        finished_first = proc.poll() is not None
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    if finished_first:
        pytest.skip("the push finished before it could be killed")
    assert sorted((p.relative_to(dest), p.stat().st_size) for p in dest.rglob("*") if p.is_file()) == before
    _ok(dest)
    r = push(built_map, str(dest), extractors=["sift"], tiles="full")
    assert r.verified and r.sent + r.reused + r.resumed == r.members
    _ok(dest)
    assert len(list((dest / "tiles").glob("*.tif"))) > 0


# -- ssh: a throwaway sshd on 127.0.0.1, skipped where OpenSSH's server or rsync is not installed ------------------

SSHD = shutil.which("sshd") or ("/usr/sbin/sshd" if Path("/usr/sbin/sshd").is_file() else None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _die_with_parent() -> None:  # the sshd exits if the test process dies
    import contextlib
    import ctypes

    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@pytest.fixture()
def sshd(tmp_path: Path):  # type: ignore[no-untyped-def]
    if SSHD is None or shutil.which("rsync") is None or shutil.which("ssh") is None:
        pytest.skip("needs OpenSSH's sshd, ssh and rsync (apt-get install openssh-server rsync)")
    d = tmp_path / "sshd"
    d.mkdir()
    for key in ("host", "client"):
        subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(d / key)], check=True)
    shutil.copyfile(d / "client.pub", d / "authorized_keys")
    port = _free_port()
    (d / "sshd_config").write_text(
        f"Port {port}\nListenAddress 127.0.0.1\nHostKey {d / 'host'}\nAuthorizedKeysFile {d / 'authorized_keys'}\n"
        "PasswordAuthentication no\nKbdInteractiveAuthentication no\nUsePAM no\nStrictModes no\nUseDNS no\n"
        f"PidFile {d / 'sshd.pid'}\nPermitRootLogin yes\n")
    Path("/run/sshd").mkdir(exist_ok=True) if os.geteuid() == 0 else None
    proc = subprocess.Popen([SSHD, "-D", "-e", "-f", str(d / "sshd_config")], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, preexec_fn=_die_with_parent)
    ssh = (f"ssh -p {port} -i {d / 'client'} -o StrictHostKeyChecking=no -o UserKnownHostsFile=/dev/null "
           "-o LogLevel=ERROR")
    user = os.environ.get("USER") or __import__("getpass").getuser()
    try:
        for _ in range(100):
            if subprocess.run([*ssh.split(), "-o", "BatchMode=yes", f"{user}@127.0.0.1", "true"],
                              capture_output=True).returncode == 0:
                break
            if proc.poll() is not None:
                pytest.skip("sshd does not start here")
            time.sleep(0.1)
        else:
            pytest.skip("cannot log in to the test sshd")
        yield f"{user}@127.0.0.1", ssh
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_push_over_ssh(built_map: Path, map_copy: Path, tmp_path: Path, sshd) -> None:  # type: ignore[no-untyped-def]
    host, ssh = sshd
    dest = tmp_path / "remote" / "maps" / "field"
    r = push(built_map, f"{host}:{dest}", extractors=["sift"], ssh=ssh)
    assert r.verified and r.sent == r.members
    _ok(dest)
    (map_copy / "ATTRIBUTION.txt").write_text("changed\n")
    r = push(map_copy, f"{host}:{dest}", extractors=["sift"], ssh=ssh)
    assert sorted(r.sent_names) == ["ATTRIBUTION.txt", "SHA256SUMS", "bundle.json"], r.sent_names
    _ok(dest)
    assert (dest / "ATTRIBUTION.txt").read_text() == "changed\n"
    assert not list(dest.parent.glob(".field.*"))
    home = tmp_path / "home"
    home.mkdir()
    (home / "notes.txt").write_text("keep me")
    with pytest.raises(PushError, match="not a map folder"):
        push(built_map, f"{host}:{home}", extractors=["sift"], ssh=ssh)
    assert (home / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize(("dest", "host", "path"), [
    ("pilot@drone.local:maps/field", "pilot@drone.local", "maps/field"),
    ("drone:/media/sd/maps/field", "drone", "/media/sd/maps/field"),
    ("/media/sd/maps/field", None, "/media/sd/maps/field"),
    ("./maps/field", None, "./maps/field"),
    ("maps/field", None, "maps/field"),
])
def test_parse_dest(dest: str, host: str | None, path: str) -> None:
    from tilegen.push import parse_dest

    assert parse_dest(dest) == (host, path)
