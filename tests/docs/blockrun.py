"""Running the docs' shell blocks: one subprocess per command, in a sandbox folder, killed with its test.

A page's ``sh`` blocks run in order in one sandbox, so a later block can use what an earlier one wrote.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import re
import resource
import shutil
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from tests.docs.docskit import ROOT, read_blocks, shell_commands

COMMAND_TIMEOUT_S = 120
# commands whose result does not depend on the sandbox: run once per session however often the docs show them
_PURE = re.compile(r"^(?:(?:tilegen|wildnav)(?: [a-z][a-z-]*)* --help|wildnav version|\S*python -m bench --list)$")


@dataclass(frozen=True)
class Ran:
    """One command's outcome: exit status, output (stdout and stderr), wall and CPU seconds."""

    where: str
    cmd: str
    returncode: int
    output: str
    seconds: float


@dataclass
class PageRun:
    """The commands of one page, run in ``sandbox``; ``ran`` stops at the first failure."""

    page: Path
    sandbox: Path
    ran: list[Ran] = field(default_factory=list)

    @property
    def failure(self) -> Ran | None:
        return next((r for r in self.ran if r.returncode != 0), None)


def _die_with_parent() -> None:
    """preexec_fn: the child gets SIGKILL when the test process dies (Linux)."""
    with contextlib.suppress(OSError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG



def run_command(cmd: str, cwd: Path, env: dict[str, str], timeout_s: float = COMMAND_TIMEOUT_S,
                where: str = "") -> Ran:  # fmt: skip
    """Run ``cmd`` with bash in ``cwd`` in its own process group; on timeout the group is killed (status 124)."""
    t0 = time.monotonic()
    proc = subprocess.Popen(["bash", "-c", cmd], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True, preexec_fn=_die_with_parent)  # fmt: skip
    try:
        out, _ = proc.communicate(timeout=timeout_s)
        code = proc.returncode
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        code, out = 124, out + f"\n[killed after {timeout_s:.0f} s]"
    finally:
        with contextlib.suppress(ProcessLookupError, PermissionError):  # nothing the command started outlives it
            os.killpg(proc.pid, signal.SIGKILL)
    return Ran(where, cmd, code, out, time.monotonic() - t0)


def children_cpu_seconds() -> float:
    """CPU seconds of every finished child process so far (user + system)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


class PureCache:
    """Results of sandbox-independent commands (``--help``, ``version``), shared by the pages (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._done: dict[str, Ran] = {}

    def get(self, bare: str) -> Ran | None:
        with self._lock:
            return self._done.get(bare)

    def put(self, bare: str, ran: Ran) -> None:
        with self._lock:
            self._done.setdefault(bare, ran)


def run_page(page: Path, sandbox: Path, env: dict[str, str], pure: PureCache) -> PageRun:
    """Run every ``sh`` block of ``page`` that is not marked skip; ``offline: repo`` blocks run in the repo root."""
    result = PageRun(page, sandbox)
    for b in read_blocks(page):
        if b.lang != "sh" or (b.marker and b.marker.kind == "skip"):
            continue
        cwd = ROOT if b.marker and b.marker.kind == "repo" else sandbox
        for cmd in shell_commands(b.text):
            bare = re.sub(r"\s+#.*$", "", cmd).strip()
            ran = pure.get(bare) if _PURE.match(bare) else None
            if ran is None:
                ran = run_command(cmd, cwd, env, where=b.where)
                if _PURE.match(bare) and ran.returncode == 0:
                    pure.put(bare, ran)
            result.ran.append(ran)
            if ran.returncode != 0:
                return result
    return result


def runnable_pages(pages: list[Path]) -> list[Path]:
    """The pages with at least one ``sh`` block that is not marked skip."""
    return [p for p in pages if any(b.lang == "sh" and not (b.marker and b.marker.kind == "skip")
                                    for b in read_blocks(p))]  # fmt: skip


def copy_sandbox(src: Path, dst: Path) -> Path:
    """A private copy of a sandbox (a few MB), symlinks kept as links."""
    shutil.copytree(src, dst, symlinks=True)
    return dst
