"""``tilegen push``: send a map's flight bundle to the drone, resumably, verified, without breaking the old map.

The destination ``DEST`` (a local or mounted path, or ``[user@]host:path`` over ssh) receives an *unpacked*
bundle (the members of :mod:`wildnav.mapformat.bundle`, checksum list included), so that only missing or changed members
travel. On the far side, beside ``DEST``:

* ``.NAME.push/`` is the staging folder. Members are written into it (each one atomically), unchanged members
  are hard-linked from the live ``DEST`` (or copied there, where the filesystem has no hard links), and members
  already staged by an interrupted push are kept: running the same push again resumes it.
* Once every member is staged, the staging folder is verified against ``SHA256SUMS`` (sha256 of every member,
  nothing missing, nothing extra). Only then is it swapped in: ``DEST`` -> ``.NAME.old``, ``.NAME.push`` ->
  ``DEST`` (two renames), and ``.NAME.old`` is removed. Until the swap the old map is untouched; a push cut
  between the two renames leaves the old map whole in ``.NAME.old``, and the next push puts it back first.

Over ssh the system's ``rsync`` (``--checksum --partial-dir --link-dest``) moves the bytes and ``sha256sum -c``
checks them on the drone; both must be installed at both ends. Nothing else is spoken on the wire.
"""

from __future__ import annotations

import logging
import os
import re
import shlex
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tilegen.bundle import Member, plan_bundle
from tilegen.verify import verify_bundle
from wildnav.errors import BundleError, InvalidInputError, WildnavError
from wildnav.mapformat import (
    FIXED_MTIME,
    FIXED_MTIME_NS,
    MANIFEST_NAME,
    SUMS_NAME,
    BundleFolder,
    is_bundle_file,
    parse_sums,
    sha256_file,
)

log = logging.getLogger(__name__)

_REMOTE = re.compile(r"^(?P<host>(?:[^@/:\s]+@)?[^@/:\s]+):(?P<path>.+)$")


class PushError(WildnavError, OSError):
    """A push failed; the drone's previous map is left as it was."""


@dataclass
class PushReport:
    """What :func:`push` did."""

    dest: str
    members: int
    sent: int
    sent_bytes: int
    reused: int  # unchanged members linked or copied on the far side
    resumed: int  # members already staged by an interrupted push
    verified: bool
    sent_names: list[str] = field(default_factory=list)


def parse_dest(dest: str) -> tuple[str | None, str]:
    """(``[user@]host`` or None for a local path, path)."""
    if Path(dest).exists() or dest.startswith(("/", ".", "~")) or re.match(r"^[A-Za-z]:[\\/]", dest):
        return None, dest
    m = _REMOTE.match(dest)
    return (m.group("host"), m.group("path")) if m else (None, dest)


def source_members(source: str | Path, extractors: Iterable[str] | None, tiles: str,
                   progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None,
                   flights: tuple[tuple[float, float], str | None] | None = None, models: str = "auto",
                   onnx_dir: str | Path | None = None) -> list[Member]:
    """The members to push: planned from a map folder, or read from a bundle file (checked as they are read)."""
    src = Path(source)
    if src.is_file():
        if not is_bundle_file(src):
            raise InvalidInputError(f"{src} is neither a map folder nor a flight bundle")
        b = BundleFolder(src)
        return [_BundleMember(b, n) for n in sorted(b.names()) if n in b.sums or n == SUMS_NAME]
    return plan_bundle(src, extractors, tiles, flights=flights, progress=progress, models=models,
                       onnx_dir=onnx_dir).members


class _BundleMember(Member):
    def __init__(self, bundle: BundleFolder, name: str) -> None:
        sha = bundle.sums.get(name, "")
        super().__init__(name, bundle.file_stat(bundle.root / name)[0], sha)
        self._bundle = bundle

    def open(self) -> Any:
        return self._bundle.open_file(self._bundle.root / self.name)


def _write_member(m: Member, target: Path) -> None:
    """Write ``m`` to ``target`` atomically (temp file + rename), with the bundle's fixed mtime."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".part", dir=target.parent)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as dst, m.open() as src:
            while block := src.read(1 << 20):
                dst.write(block)
            dst.flush()
            os.fsync(dst.fileno())
        os.utime(tmp, ns=(FIXED_MTIME_NS, FIXED_MTIME_NS))
        tmp.replace(target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _reuse(live: Path, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    target.unlink(missing_ok=True)
    try:
        os.link(live, target)
    except OSError:  # no hard links here (FAT/exFAT SD cards): a local copy on the far side
        tmp = target.with_name(f".{target.name}.part")
        shutil.copyfile(live, tmp)
        os.utime(tmp, ns=(FIXED_MTIME_NS, FIXED_MTIME_NS))
        tmp.replace(target)


def _paths(dest: Path) -> tuple[Path, Path]:
    return dest.with_name(f".{dest.name}.push"), dest.with_name(f".{dest.name}.old")


def _recover_local(dest: Path) -> None:
    _, old = _paths(dest)
    if not dest.exists() and old.is_dir():
        log.warning("%s: an earlier push was cut during its swap; restoring the previous map", dest)
        old.rename(dest)
    elif dest.exists() and old.exists():
        shutil.rmtree(old, ignore_errors=True)


def push_local(members: list[Member], dest: Path, *, progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None,
               on_member: Callable[[Member], None] | None = None) -> PushReport:
    """Push ``members`` to the local or mounted folder ``dest`` (see the module docstring)."""

    dest = dest.expanduser().absolute()
    if dest.exists() and not dest.is_dir():
        raise InvalidInputError(f"{dest} exists and is not a folder")
    if dest.is_dir() and any(dest.iterdir()) and not any((dest / n).is_file() for n in (SUMS_NAME, MANIFEST_NAME)):
        raise InvalidInputError(f"{dest} exists and is not a map folder: it would be replaced; push into a folder of "
                                f"its own, e.g. {dest / 'NAME'}")
    dest.parent.mkdir(parents=True, exist_ok=True)
    _recover_local(dest)
    stage, old = _paths(dest)
    stage.mkdir(exist_ok=True)
    live_sums: dict[str, str] = {}
    if (dest / SUMS_NAME).is_file():
        try:
            live_sums = parse_sums((dest / SUMS_NAME).read_text(encoding="utf-8"))
        except BundleError:
            live_sums = {}
    walk: Callable[[Iterable[Any]], Iterable[Any]] = progress or (lambda xs: xs)
    sent = sent_bytes = reused = resumed = 0
    sent_names: list[str] = []
    for m in walk(members):
        target = stage / m.name
        if target.is_file() and target.stat().st_size == m.size and sha256_file(target) == m.sha256:
            resumed += 1
        elif (live_sums.get(m.name) == m.sha256 or m.name == SUMS_NAME) and (dest / m.name).is_file() \
                and sha256_file(dest / m.name) == m.sha256:
            _reuse(dest / m.name, target)
            reused += 1
        else:
            _write_member(m, target)
            sent += 1
            sent_bytes += m.size
            sent_names.append(m.name)
        if on_member is not None:
            on_member(m)
    wanted = {m.name for m in members}
    for p in sorted(stage.rglob("*"), reverse=True):  # what an earlier, different push left behind
        rel = p.relative_to(stage).as_posix()
        if p.is_file() and rel not in wanted:
            p.unlink()
        elif p.is_dir() and not any(p.iterdir()):
            p.rmdir()
    _, problems = verify_bundle(stage)
    if problems:
        raise PushError(f"{dest}: the staged map failed verification ({len(problems)} problem(s), first: "
                        f"{problems[0].member}: {problems[0].message}); the previous map is untouched, push again")
    if dest.exists():
        dest.rename(old)
    stage.rename(dest)
    shutil.rmtree(old, ignore_errors=True)
    return PushReport(str(dest), len(members), sent, sent_bytes, reused, resumed, True, sent_names)


# -- over ssh ------------------------------------------------------------------------------------------------------


def _run(cmd: list[str], what: str, **kw: Any) -> subprocess.CompletedProcess[str]:
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, **kw)
    except FileNotFoundError as exc:
        raise PushError(f"{what}: {cmd[0]} is not installed here (tilegen push over ssh needs ssh and rsync)") from exc
    return res


class _SshSession:
    """One ssh connection (an OpenSSH ControlMaster) shared by every command and the rsync of a push."""

    def __init__(self, ssh: str, host: str) -> None:
        self.host = host
        self._dir = tempfile.mkdtemp(prefix="tilegen-ssh-")
        self.base = [*shlex.split(ssh), "-o", "BatchMode=yes", "-o", f"ControlPath={self._dir}/cm"]
        try:
            self._master = subprocess.Popen([*self.base, "-o", "ControlMaster=yes", "-N", host],
                                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        except FileNotFoundError as exc:
            shutil.rmtree(self._dir, ignore_errors=True)
            raise PushError(f"{self.base[0]} is not installed here (a push over ssh needs ssh and rsync)") from exc
        sock = Path(self._dir) / "cm"
        for _ in range(600):  # up to 60 s for a slow link
            if sock.exists():
                return
            if self._master.poll() is not None:
                err = (self._master.stderr.read() if self._master.stderr else b"").decode(errors="replace").strip()
                self.close()
                raise PushError(f"cannot connect to {host} over ssh: {err[-400:] or 'ssh exited'}")
            time.sleep(0.1)
        self.close()
        raise PushError(f"cannot connect to {host} over ssh: no answer in 60 s")

    def close(self) -> None:
        if self._master.poll() is None:
            self._master.terminate()
            try:
                self._master.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self._master.kill()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> _SshSession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def push_ssh(members: list[Member], host: str, path: str, *, ssh: str = "ssh",
             progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None) -> PushReport:
    """Push ``members`` to ``host:path`` with the system's rsync over ssh, then verify with sha256sum there."""
    dest = path.rstrip("/") or path
    name = Path(dest).name
    parent = str(Path(dest).parent)
    stage, old = f"{parent}/.{name}.push", f"{parent}/.{name}.old"
    q = shlex.quote
    walk: Callable[[Iterable[Any]], Iterable[Any]] = progress or (lambda xs: xs)
    with _SshSession(ssh, host) as session, tempfile.TemporaryDirectory(prefix="tilegen-push-") as tmpdir:

        def remote(script: str, what: str) -> str:
            res = _run([*session.base, host, f"sh -c {q(script)}"], what)
            if res.returncode != 0:
                why = (res.stderr or res.stdout).strip()[-400:]
                raise PushError(f"{host}:{dest}: {what} failed ({res.returncode}): {why}; the old map is untouched")
            return res.stdout

        d = q(dest)
        guard = (f"if [ -d {d} ] && [ -n \"$(ls -A {d})\" ] && [ ! -f {d}/{SUMS_NAME} ] "
                 f"&& [ ! -f {d}/{MANIFEST_NAME} ]; "
                 "then echo 'the destination exists and is not a map folder: it would be replaced; push into a "
                 "folder of its own' >&2; exit 3; fi; ")
        state = remote(f"set -e; {guard}mkdir -p {q(parent)}; "
                       f"if [ ! -e {q(dest)} ] && [ -d {q(old)} ]; then mv {q(old)} {q(dest)}; fi; "
                       f"mkdir -p {q(stage)}; command -v rsync >/dev/null; command -v sha256sum >/dev/null; "
                       f"if [ -d {q(dest)} ]; then echo live; fi", "preparing the far side (needs rsync and sha256sum)")
        local = Path(tmpdir)
        for m in walk(members):  # a local image of the bundle (hard links to the map's files where possible)
            target = local / m.name
            target.parent.mkdir(parents=True, exist_ok=True)
            if m.path is not None:
                try:
                    os.link(m.path, target)
                    continue
                except OSError:
                    pass
            _write_member(m, target)
        cmd = ["rsync", "-r", "--checksum", "--delete", "--partial-dir=.rsync-partial", "--out-format=%n",
               "-e", " ".join(q(a) for a in session.base)]
        if "live" in state:
            cmd.append(f"--link-dest=../{name}")
        res = _run([*cmd, f"{local}/", f"{host}:{stage}/"], "rsync")
        if res.returncode != 0:
            raise PushError(f"{host}:{dest}: rsync failed ({res.returncode}): {res.stderr.strip()[-400:]}; "
                            "the previous map is untouched, push again to resume")
        sent_names = list(dict.fromkeys(ln for ln in res.stdout.splitlines() if ln and not ln.endswith("/")))
        by_name = {m.name: m for m in members}
        listing = remote(f"set -e; cd {q(stage)}; find . -type f ! -path './.rsync-partial/*' -exec touch -m -d "
                         f"@{FIXED_MTIME} {{}} +; find . -type f ! -path './.rsync-partial/*' | sort; "
                         f"sha256sum -c --quiet {SUMS_NAME} >&2", "verifying the staged map (sha256sum -c)")
        there = {ln[2:] for ln in listing.splitlines() if ln.startswith("./")}
        if there != set(by_name):
            odd = sorted(there ^ set(by_name))
            raise PushError(f"{host}:{dest}: the staged map holds other members than the bundle (first: {odd[0]}); "
                            "the previous map is untouched, push again")
        remote(f"set -e; cd {q(parent)}; if [ -e {q(dest)} ]; then mv {q(dest)} {q(old)}; fi; "
               f"mv {q(stage)} {q(dest)}; rm -rf {q(old)}", "swapping the new map in")
    return PushReport(f"{host}:{dest}", len(members), len(sent_names),
                      sum(by_name[n].size for n in sent_names if n in by_name), len(members) - len(sent_names), 0,
                      True, sent_names)


def push(source: str | Path, dest: str, *, extractors: Iterable[str] | None = None, tiles: str = "none",
         ssh: str = "ssh", progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None,
         on_member: Callable[[Member], None] | None = None,
         flights: tuple[tuple[float, float], str | None] | None = None, models: str = "auto",
         onnx_dir: str | Path | None = None) -> PushReport:
    """Push the flight bundle of ``source`` (a map folder or a ``.wnav`` file) to ``dest`` (``flights``,
    ``models``, ``onnx_dir``: as for :func:`tilegen.bundle.pack`, from a map folder)."""
    members = source_members(source, extractors, tiles, flights=flights, models=models, onnx_dir=onnx_dir)
    host, path = parse_dest(dest)
    if host is None:
        return push_local(members, Path(path), progress=progress, on_member=on_member)
    return push_ssh(members, host, path, ssh=ssh, progress=progress)
