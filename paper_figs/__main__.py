"""`python -m paper_figs [--full] [--only NAME ...] [--out DIR]`: regenerate thesis figures."""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import time
from pathlib import Path

from tqdm import tqdm

from paper_figs.registry import EXPERIMENTS, format_table, load


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m paper_figs", description=__doc__,
        epilog="experiments: " + ", ".join(sorted(EXPERIMENTS)),
    )  # fmt: skip
    parser.add_argument("--full", action="store_true", help="thesis-sized settings (slow)")
    parser.add_argument("--only", nargs="+", metavar="NAME", choices=sorted(EXPERIMENTS),
                        help="run only these experiments (names below; default: all)")
    parser.add_argument("--out", type=Path, default=Path("paper_figs_out"),
                        help="where figures, the cache and REPRODUCTION.md go "
                             "(default: paper_figs_out)")
    args = parser.parse_args(argv)
    names = args.only or list(EXPERIMENTS)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        probe = args.out / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        parser.error(f"--out {args.out} is not a writable folder ({err.strerror or err})")
    results = {}
    for name in (bar := tqdm(names, desc="paper_figs", unit="exp")):
        bar.set_postfix_str(name)
        t0 = time.perf_counter()
        results[name] = load(name).run(quick=not args.full, out=args.out)
        tqdm.write(f"{name}: {len(results[name])} rows in {time.perf_counter() - t0:.1f} s")
    text = format_table(results)
    mode = "full" if args.full else "quick"
    text += (
        f"\nMode: {mode}. Machine: {platform.node()} ({platform.machine()}, "
        f"{platform.processor() or 'cpu'}), Python {platform.python_version()}, "
        f"commit {_commit()}.\n"
    )
    (args.out / "REPRODUCTION.md").write_text(text)
    print(f"wrote {args.out / 'REPRODUCTION.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
