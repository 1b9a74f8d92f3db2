"""Partition discovery's file walk (partitions.local_files) finds what glob.glob finds."""

from __future__ import annotations

import glob
import os

import pytest

from doughbuild.partitions import local_files


def _tree(root):
    for rel in ("rec/s0/e1/a.bin", "rec/s0/e1/b.bin", "rec/s0/e1/.hidden.bin", "rec/s0/e2/a.bin",
                "rec/s0/.e3/a.bin", "rec/s1/e10/a.bin", "rec/s1/e10/a.txt", "rec/s1/e9/x/a.bin",
                "rec/s1.x/e1/a.bin", "rec/top.bin", "cal/s0/c.yaml", "cal/s0/.c.yaml"):
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(rel.encode())
    (root / "rec/s1/e11").mkdir()
    (root / "rec/s1/e11/d.bin").mkdir()                                  # a folder named like a file
    os.symlink(root / "rec/s0/e1/a.bin", root / "rec/s1/e10/link.bin")    # a link to a file counts
    os.symlink(root / "nowhere", root / "rec/s1/e10/broken.bin")          # a broken link does not
    os.symlink(root / "rec/s0", root / "rec/s2")                          # a linked folder is walked


@pytest.mark.parametrize("pattern", ["rec/*/*/*.bin", "rec/*/*/a.bin", "rec/s0/*/*", "rec/*/e1/*.bin",
                                     "rec/*/.*/*.bin", "rec/*/*/.*", "rec/s[01]/e?/*.bin", "rec/*.bin",
                                     "rec/s1/e10/a.bin", "rec/s1/*/d.bin", "cal/s0/*.yaml", "cal/*/*",
                                     "rec/**/*.bin", "rec/*/*/*/*.bin", "nothing/*/*", "rec/s9/*/*"])
def test_local_files_are_globs_files(tmp_path, pattern):
    _tree(tmp_path)
    root = str(tmp_path)
    want = [(f, os.path.relpath(f, root)) for f in sorted(glob.glob(os.path.join(root, pattern), recursive=True))
            if os.path.isfile(f)]
    assert local_files(root, pattern) == want
