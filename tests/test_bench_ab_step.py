"""benchmarks/ab_step.py: the reference commit's package importable beside this checkout's, under its own name."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from helpers import load_benchmark


def test_the_reference_package_imports_alone_under_its_own_name(tmp_path):
    ab = load_benchmark("ab_step")
    name, folder = ab.reference_package("HEAD", tmp_path)
    try:
        assert name.startswith("mpp_ref_") and (Path(folder) / name / "envs" / "batch.py").is_file()
        code = (f"import sys; sys.path.insert(0, {folder!r}); import {name}.envs.batch as m; "
                "print(m.__file__); print(sorted(k for k in sys.modules if k.split('.')[0] == 'mpp_env'))")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, check=True)
        where, others = out.stdout.splitlines()
        assert Path(where).resolve().is_relative_to(Path(folder).resolve())
        assert others == "[]"  # nothing of this checkout's package came along
        assert "mpp_env" not in (Path(folder) / name / "envs" / "kernels.py").read_text()
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(ab.worktree("HEAD", tmp_path))],
                       cwd=ab.ROOT, capture_output=True)
