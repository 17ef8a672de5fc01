"""Digests of facecloud's outputs on built-in and real data, to check that a change keeps them.

A layout change (moving code, renaming, context objects) or a memory change that keeps the
per-point arithmetic must leave every output byte for byte as it was. This runs, with the
``facecloud`` importable from ``--src`` (default: this checkout's ``src``):

* ``facecloud demo`` (every file but ``viewer.html``, whose page embeds the build);
* ``facecloud morph`` of real RAP3DF pairs (``PAIRS``: tilts, turns, smiles, a hand in view,
  refused ones with ``--force``) and a 3-keyframe sequence, 4-5 frames each;
* a refused pair of different people (its message and exit code), ``facecloud align`` and
  ``facecloud match``;

and prints ``sha256  path`` of every file, sorted (also written to ``OUT/SUMS``). Compare two
trees with ``diff``::

    .venv/bin/python benchmarks/digest_outputs.py --out /tmp/a                 # this checkout
    .venv/bin/python benchmarks/digest_outputs.py --src ../other/src --out /tmp/b
    diff /tmp/a/SUMS /tmp/b/SUMS && echo IDENTICAL

About 80 s. The real pairs need ``../shared/data`` (``FACECLOUD_DATA`` overrides); without it
only the demo runs.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
DATA = Path(os.environ.get("FACECLOUD_DATA", HERE.parent.parent / "shared" / "data"))

# (subject, source capture, target capture): tuning and validation people alike
PAIRS = [
    ("07RI3W42UF", "front", "left"),
    ("1NDPQ4Y", "front", "0Z4ARAV"),
    ("0SZZJUV", "3K5XSYW", "front"),
    ("2XUNTVA", "front", "AAVZ0GL"),
    ("3GXDQET", "front", "5QQ4PNS"),
    ("5HNLC4F", "610WVCG", "front"),
    ("6BPKZTY", "front", "MM7IM2P"),
    ("1F6XI0Y", "front", "HEK3WGR"),
]
SEQUENCE = ("3OF2MLZ", ("front", "QZ9CTG5", "front"))


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--src", default=str(HERE.parent / "src"), help="the facecloud to run")
    p.add_argument("--out", required=True, help="work folder (replaced)")
    args = p.parse_args()
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    env = {**os.environ, "PYTHONPATH": str(Path(args.src).resolve())}

    def run(name: str, *argv: str, expect_ok: bool = True) -> None:
        res = subprocess.run(
            [sys.executable, "-m", "facecloud", *argv],
            cwd=out,
            env=env,
            capture_output=True,
            text=True,
        )
        if expect_ok and res.returncode != 0:
            sys.exit(f"{name}: exit {res.returncode}: {res.stderr.strip()[-300:]}")
        (out / f"{name}.exit").write_text(
            f"{res.returncode}\n{res.stderr if not expect_ok else ''}"
        )

    run("demo", "demo", "--out", "demo")
    rap = DATA / "rap3df"
    if rap.is_dir():
        depth = lambda s, c: str(rap / f"subject_{s}" / f"{c}_depth.png")  # noqa: E731
        for i, (s, a, b) in enumerate(PAIRS):
            run(f"m{i}", "morph", depth(s, a), depth(s, b), "--frames", "4", "--out", f"m{i}",
                "--force")  # fmt: skip
        s, caps = SEQUENCE
        run("seq", "morph", *(depth(s, c) for c in caps), "--frames", "5", "--out", "seq")
        run("different", "morph", depth("1NDPQ4Y", "front"), depth("07RI3W42UF", "front"),
            "--frames", "3", "--out", "different", expect_ok=False)  # fmt: skip
        res = subprocess.run(
            [sys.executable, "-m", "facecloud", "align", depth("3OF2MLZ", "front"),
             depth("3OF2MLZ", "6OKQ99W")],
            cwd=out, env=env, capture_output=True, text=True,
        )  # fmt: skip
        (out / "align.txt").write_text(res.stdout)
        run("match", "match", depth("2S1OM9A", "front"), depth("2S1OM9A", "9NT3VKT"),
            "--out", "match.npz")  # fmt: skip
    lines = []
    for f in sorted(q for q in out.rglob("*") if q.is_file()):
        if f.name in ("SUMS", "viewer.html"):
            continue
        lines.append(f"{hashlib.sha256(f.read_bytes()).hexdigest()}  {f.relative_to(out)}")
    (out / "SUMS").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
