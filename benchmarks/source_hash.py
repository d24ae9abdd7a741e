"""A result's code, named by content: sha1 (12 hex digits) of every .py and .yaml file under tqc_jax/, envs/,
benchmarks/ and configs/, by path and content. Benchmarks record it beside the git commit because the device
machine's copy can carry stale git metadata (session 12's JSONs named a commit two behind the tree they ran).

    python benchmarks/source_hash.py                 # this checkout's working tree
    python benchmarks/source_hash.py --commits 20    # each of the last 20 commits: find the one a result ran
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SOURCE_DIRS = ("tqc_jax", "envs", "benchmarks", "configs")


def source_hash(root: Path = ROOT) -> str:
    h = hashlib.sha1()
    for d in SOURCE_DIRS:
        for path in sorted((Path(root) / d).rglob("*")):
            if path.suffix in (".py", ".yaml") and path.is_file() and "__pycache__" not in path.parts:
                h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:12]


def commit_hash(commit: str) -> str:
    """source_hash of a commit's tree (its SOURCE_DIRS exported with `git archive`)."""
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(["git", "archive", commit, *SOURCE_DIRS], cwd=ROOT, capture_output=True, check=True)
        subprocess.run(["tar", "x", "-C", tmp], input=archive.stdout, check=True)
        return source_hash(Path(tmp))


def main(argv: list[str]) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--commits", type=int, default=0, help="also the hash of each of the last N commits")
    a = p.parse_args(argv)
    print(f"working tree {source_hash()}")
    if a.commits:
        log = subprocess.run(["git", "log", f"-{a.commits}", "--format=%h %s"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.splitlines()
        for line in log:
            commit, subject = line.split(" ", 1)
            print(f"{commit} {commit_hash(commit)} {subject[:70]}")


if __name__ == "__main__":
    main(sys.argv[1:])
