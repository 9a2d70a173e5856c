"""Snapshot every output of sunlit on two bundles, and compare two snapshots: the check that a
refactoring changed no result.

    python tools/snapshot.py take SRC_DIR OUT_DIR [--bundle DIR ...]
    python tools/snapshot.py compare A B

``take`` runs the code under ``SRC_DIR/src`` (a checkout or a ``git worktree`` of another
commit) on each bundle: ``sunlit prepare --force`` into a fresh cache, ``sunlit run
--save-frames``, ``sunlit run --model thesis --filter kalman`` and ``sunlit eval`` when the
bundle has a truth file. Default bundles: ``examples/courtyard`` and a copy of it degraded by
``tools/degrade_fixture.py --preset harsh`` with ``[camera] stabilize`` and ``refine_pose`` on
(made once under ``OUT_DIR/../harsh``).

``compare`` checks ``.npz`` arrays bitwise (NaN equal to NaN), JSON files key by key except
timings, JSONL files record by record (key order aside), every other file (CSV, PNG)
byte for byte; MP4s are skipped (their container holds the encoder's time). It prints each
difference and the count, and exits 1 when there is one.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TIMINGS = {"seconds", "elapsed_s", "timings", "created", "code_version"}


def _sunlit(src: Path, *args: str) -> None:
    env = dict(os.environ, PYTHONPATH=str(src / "src"))
    subprocess.run([sys.executable, "-m", "sunlit", *args], env=env, check=True, stdout=subprocess.DEVNULL)


def harsh_bundle(where: Path) -> Path:
    """The courtyard degraded like a real camera, with stabilisation and pose refinement on."""
    if not (where / "scene.toml").is_file():
        subprocess.run([sys.executable, str(REPO / "tools" / "degrade_fixture.py"), str(REPO / "examples" / "courtyard"),
                        str(where), "--preset", "harsh"], check=True, stdout=subprocess.DEVNULL)
        toml = (where / "scene.toml").read_text()
        (where / "scene.toml").write_text(toml.replace("[camera]\n", "[camera]\nstabilize = true\nrefine_pose = true\n", 1))
    return where


def take(src: Path, out: Path, bundles: list[Path]) -> None:
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    for bundle in bundles:
        name = bundle.name
        cache = out / f"{name}_cache"
        _sunlit(src, "prepare", str(bundle), "--cache", str(cache), "--force", "--quiet")
        _sunlit(src, "run", str(bundle), "--cache", str(cache), "--out", str(out / f"{name}_run"), "--save-frames",
                "--quiet")
        _sunlit(src, "run", str(bundle), "--cache", str(cache), "--out", str(out / f"{name}_thesis_kalman"),
                "--model", "thesis", "--filter", "kalman", "--quiet")
        if "[truth]" in (bundle / "scene.toml").read_text():
            _sunlit(src, "eval", str(bundle), "--cache", str(cache), "--out", str(out / f"{name}_run"), "--quiet")
        print(f"{name}: snapshot in {out}")


def _npz_differences(a: Path, b: Path, rel: Path) -> list[str]:
    za, zb = np.load(a, allow_pickle=True), np.load(b, allow_pickle=True)
    out = [f"{rel}: key {k} missing" for k in za.files if k not in zb.files]
    for k in za.files:
        if k in zb.files:
            x, y = za[k], zb[k]
            if x.shape != y.shape or not np.array_equal(x, y, equal_nan=x.dtype.kind == "f"):
                out.append(f"{rel}: array {k} differs")
    return out


def _file_differences(a: Path, b: Path, rel: Path) -> list[str]:
    if a.suffix == ".npz":
        return _npz_differences(a, b, rel)
    if a.read_bytes() == b.read_bytes():
        return []
    if a.suffix == ".jsonl":
        rows = [[json.loads(x) for x in f.read_text().splitlines() if x.strip()] for f in (a, b)]
        return [] if rows[0] == rows[1] else [f"{rel}: records differ"]
    if a.suffix == ".json":
        ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
        keys = (set(ja) | set(jb)) - TIMINGS
        return [f"{rel}: key {k} differs" for k in sorted(keys) if ja.get(k) != jb.get(k)]
    return [f"{rel}: bytes differ"]


def compare(a: Path, b: Path) -> int:
    problems, n = [], 0
    for fa in sorted(p for p in a.rglob("*") if p.is_file() and p.suffix != ".mp4"):
        rel = fa.relative_to(a)
        fb = b / rel
        n += 1
        problems += [f"{rel}: missing in {b}"] if not fb.is_file() else _file_differences(fa, fb, rel)
    for p in problems:
        print(p)
    print(f"{n} files compared, {len(problems)} differences")
    return 1 if problems else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("take", help="run SRC_DIR's sunlit on the bundles, outputs under OUT_DIR")
    t.add_argument("src", type=Path)
    t.add_argument("out", type=Path)
    t.add_argument("--bundle", type=Path, action="append", help="a bundle (repeatable; default the two above)")
    c = sub.add_parser("compare", help="compare two snapshots")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    args = parser.parse_args()
    if args.command == "compare":
        return compare(args.a, args.b)
    bundles = args.bundle or [REPO / "examples" / "courtyard", harsh_bundle(args.out.resolve().parent / "harsh")]
    take(args.src.resolve(), args.out.resolve(), [b.resolve() for b in bundles])
    return 0


if __name__ == "__main__":
    sys.exit(main())
