"""Run every benchmark module and print their tables (``make bench``).

Each ``benchmarks/bench_*.py`` exposes ``run(quick: bool = False) -> str`` returning a markdown table with
the baseline measured side by side and the ratio; each runs in a fresh interpreter. The tables are also
written to ``bench_out/results.md``. Usage: ``python -m benchmarks.run_all [--quick] [NAME ...]`` (names
without the ``bench_`` prefix).
"""

from __future__ import annotations

import argparse
import importlib
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

from cnmprep.runtime import tune_allocator

HERE = Path(__file__).resolve().parent


def available() -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("names", nargs="*", help=f"benchmarks to run (default all: {', '.join(available())})")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions (same input sizes)")
    parser.add_argument("--out", default="bench_out/results.md")
    parser.add_argument("--one", metavar="NAME", help=argparse.SUPPRESS)  # internal: run one in this process
    args = parser.parse_args(argv)
    if args.one:
        tune_allocator()  # as the command-line tools do (cnmprep.runtime)
        print(importlib.import_module(f"benchmarks.bench_{args.one}").run(quick=args.quick))
        return 0
    names = args.names or available()
    unknown = sorted(set(names) - set(available()))
    if unknown:
        parser.error(f"unknown benchmark(s) {unknown}; available: {available()}")
    header = (f"# Benchmarks\n\nmachine: {platform.processor() or platform.machine()}, "
              f"{torch.get_num_threads()} torch threads, python {platform.python_version()}, "
              f"torch {torch.__version__}, cuda {'yes' if torch.cuda.is_available() else 'no'}\n")
    sections, failed = [header], []
    print(header, flush=True)
    for name in names:
        start = time.perf_counter()
        # each benchmark in a fresh interpreter: the memory a previous one left behind (heap size and
        # fragmentation, hundreds of MB for the unfold baseline) measurably slows the next one's timings
        proc = subprocess.run([sys.executable, "-m", "benchmarks.run_all", "--one", name]
                              + (["--quick"] if args.quick else []), capture_output=True, text=True)
        if proc.returncode == 0:
            table = proc.stdout
        else:
            failed.append(name)
            table = f"## {name}: FAILED\n\n```\n{proc.stdout[-4000:]}{proc.stderr[-8000:]}```\n"
        text = f"{table.rstrip()}\n\n({name}: {time.perf_counter() - start:.0f} s)\n"
        print(text, flush=True)
        sections.append(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(sections))
    print(f"tables written to {out}")
    if failed:
        print(f"failed benchmarks: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
