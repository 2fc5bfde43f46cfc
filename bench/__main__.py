"""Run the benchmarks: ``python -m bench`` (all), ``python -m bench accuracy scale`` (some), ``--list``.

Every ``bench/bench_<name>.py`` module with a ``main()`` is a benchmark. Each runs in its own Python process
(so one that crashes or leaks memory does not take the others down, and each one's peak RSS is its own);
the runner keeps going when one fails and exits non-zero at the end if any did. Arguments after ``--`` are
passed to the selected benchmarks' ``main`` through ``sys.argv``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent

_CHILD = """
import sys, inspect, importlib
sys.argv = [{path!r}] + {args!r}
mod = importlib.import_module({module!r})
main = getattr(mod, "main", None)
if main is None:
    sys.exit("bench: {module} has no main()")
rc = main()
sys.exit(rc if isinstance(rc, int) else 0)
"""


def discover() -> dict[str, Path]:
    """``{name: path}`` of every ``bench/bench_<name>.py``, sorted by name."""
    return {p.stem.removeprefix("bench_"): p for p in sorted(BENCH_DIR.glob("bench_*.py"))}


def _select(names: list[str], found: dict[str, Path]) -> list[str]:
    if not names:
        return list(found)
    chosen = []
    for n in names:
        key = Path(n).stem.removeprefix("bench_")
        if key not in found:
            raise SystemExit(f"bench: no benchmark {n!r}; choose from {', '.join(found) or '(none)'}")
        chosen.append(key)
    return chosen


def run_one(name: str, path: Path, args: list[str]) -> tuple[int, float]:
    """Run ``bench.bench_<name>.main()`` in a child interpreter; returns (exit code, seconds)."""
    code = _CHILD.format(path=str(path), args=list(args), module=f"bench.{path.stem}")
    t0 = time.perf_counter()
    try:
        rc = subprocess.call([sys.executable, "-c", code], cwd=ROOT)
    except KeyboardInterrupt:
        rc = 130
    return rc, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, extra = argv[:i], argv[i + 1:]
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="benchmarks to run (default: all), e.g. accuracy")
    parser.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    args = parser.parse_args(argv)
    found = discover()
    if args.list:
        for name, path in found.items():
            print(f"{name:12s} {path.relative_to(ROOT)}")
        return 0
    chosen = _select(args.names, found)
    results: list[tuple[str, int, float]] = []
    for name in chosen:
        print(f"\n=== bench {name} ({found[name].relative_to(ROOT)}) ===", flush=True)
        rc, secs = run_one(name, found[name], extra)
        results.append((name, rc, secs))
        if rc == 130:
            break
    print("\n=== benchmarks ===")
    print(f"{'benchmark':14s} {'status':8s} {'time':>8s}")
    for name, rc, secs in results:
        print(f"{name:14s} {'ok' if rc == 0 else f'FAIL {rc}':8s} {secs:7.1f}s")
    print(f"results: {(BENCH_DIR / 'RESULTS.md').relative_to(ROOT)}")
    return 0 if all(rc == 0 for _, rc, _ in results) else 1


if __name__ == "__main__":
    sys.exit(main())
