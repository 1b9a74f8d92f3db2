"""The import rules of the packages (README "Architecture"), read from the import
statements of every module, so a rule broken anywhere fails here by name.

- doughbuild: the engine; imports no stage module and no point-cloud library. Only its
  CLI may import the simulator (for `simulate` and `demo`).
- doughbuild.stage: the stage API; imports nothing of ours.
- stages: stage modules import `doughbuild.stage` and helper modules (`stages.lib`), never
  another stage module; helpers import `doughbuild.stage` and other helpers.
- doughrig, doughtrain: import nothing of ours.
"""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = {"doughbuild", "stages", "doughrig", "doughtrain", "benchmarks", "tests"}
POINT_CLOUD = {"open3d", "trimesh", "point_cloud_utils", "fpsample", "cv2"}


def modules(package: str):
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        yield name, path


def imports(name: str, path: Path) -> set[str]:
    """Every module an import statement names, relative imports resolved."""
    found = set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                anchor = ".".join(parts[: len(parts) - node.level + 1])
                base = f"{anchor}.{base}" if node.module else anchor
            found.add(base)
            found.update(f"{base}.{a.name}" for a in node.names)
    return found


def top(module: str) -> str:
    return module.split(".")[0]


def broken(package: str, allowed) -> list[str]:
    out = []
    for name, path in modules(package):
        for imp in sorted(imports(name, path)):
            why = allowed(name, imp)
            if why:
                out.append(f"{path.relative_to(ROOT)}: imports {imp} ({why})")
    return out


def engine_rule(name, imp):
    if top(imp) in POINT_CLOUD:
        return "the engine imports no point-cloud library"
    if top(imp) == "stages":
        return "the engine imports no stage"
    if top(imp) == "doughrig" and name != "doughbuild.cli":
        return "only the CLI may call the simulator"
    if top(imp) in OURS - {"doughbuild", "doughrig"}:
        return "the engine imports nothing else of ours"
    if name == "doughbuild.stage" and top(imp) in OURS:
        return "the stage API imports nothing of ours"
    return None


def stage_rule(name, imp):
    if top(imp) in OURS - {"stages", "doughbuild"}:
        return "stages import only the stage API and helpers"
    if top(imp) == "doughbuild" and imp not in ("doughbuild", "doughbuild.stage") and \
            not imp.startswith("doughbuild.stage."):
        return "stages import only doughbuild.stage from the engine"
    if imp in ("stages", "stages.lib") or imp.startswith("stages.lib."):
        return None
    if top(imp) == "stages" and imp.split(".")[1] != name.split(".")[-1]:
        return "a stage module never imports another stage module; share code through stages.lib"
    return None


def own_only(package):
    def rule(name, imp):
        if top(imp) in OURS and top(imp) != package:
            return f"{package} imports nothing of ours"
        return None
    return rule


@pytest.mark.parametrize("package,rule", [("doughbuild", engine_rule), ("stages", stage_rule),
                                          ("doughrig", own_only("doughrig")), ("doughtrain", own_only("doughtrain"))])
def test_import_rules(package, rule):
    assert broken(package, rule) == []


def test_helpers_import_no_stage_module():
    # stages.lib.* may import each other, never a stage module (stages.crop, ...).
    bad = [f"{name}: {imp}" for name, path in modules("stages") if name.startswith("stages.lib")
           for imp in imports(name, path) if top(imp) == "stages" and not imp.startswith("stages.lib")
           and imp != "stages"]
    assert bad == []


def test_the_rules_catch_a_violation(tmp_path):
    """The checker itself: a stage importing another stage, and the engine importing a stage."""
    f = tmp_path / "x.py"
    f.write_text("from stages.crop import CropParams\nimport open3d\n")
    found = imports("stages.floor", f)
    assert stage_rule("stages.floor", "stages.crop") and stage_rule("stages.floor", "stages.crop.CropParams")
    assert "stages.crop" in found
    assert engine_rule("doughbuild.plan", "stages.lib.bagio") and engine_rule("doughbuild.run", "open3d")
    assert engine_rule("doughbuild.cli", "doughrig") is None and engine_rule("doughbuild.plan", "doughrig")
    assert stage_rule("stages.floor", "stages.lib.cloud") is None
    assert stage_rule("stages.floor", "doughbuild.plan")


def test_importing_the_stage_modules_loads_no_heavy_library():
    """The planner imports every stage module for its parameter model: that must not pay for
    Open3D or trimesh (about 1.1 s per command)."""
    names = [n for n, _ in modules("stages")]
    code = ("import sys\n" + "".join(f"import {n}\n" for n in names) +
            "print(sorted(m for m in ('open3d', 'trimesh') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_demo_template_is_the_pipeline():
    """The demo's pipeline ships as package data; it is the repository's pipeline.yaml."""
    assert (ROOT / "doughbuild" / "demo.yaml").read_bytes() == (ROOT / "pipeline.yaml").read_bytes()


def names_a_test_module(imp: str) -> bool:
    """tests.test_x, tests.test_x.name, or test_x as a top-level module (rootdir on sys.path)."""
    parts = imp.split(".")
    parts = parts[1:] if parts[0] == "tests" else parts
    return bool(parts) and parts[0].startswith("test_")


def test_no_test_module_imports_another(tmp_path):
    """Test modules share helpers through tests.support, never by importing each other."""
    bad = [f"{path.relative_to(ROOT)}: imports {imp}" for name, path in modules("tests")
           for imp in sorted(imports(name, path)) if names_a_test_module(imp)]
    assert bad == []
    f = tmp_path / "x.py"  # the checker itself: absolute, relative and top-level imports of a test module
    f.write_text("from tests.test_bagio import Msgs\nfrom .test_ingest import rig\nimport test_plan\n"
                 "from tests.support.bags import write_bag\nfrom tests.conftest import REAL\n")
    found = {imp for imp in imports("tests.test_keyframes", f) if names_a_test_module(imp)}
    assert {"tests.test_bagio", "tests.test_ingest", "test_plan"} <= found
    assert not any(imp.startswith(("tests.support", "tests.conftest")) for imp in found)
