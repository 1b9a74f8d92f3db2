"""The code digest rule: a stage's module plus the local modules it imports, transitively."""

import sys
import textwrap

import pytest

from doughbuild import stageapi


@pytest.fixture
def pkg(tmp_path, monkeypatch):
    root = tmp_path / "mypkg"
    root.mkdir()
    (root / "__init__.py").write_text("")
    (root / "helpers.py").write_text("def h():\n    return 1\n")
    (root / "deep.py").write_text("X = 1\n")
    (root / "other.py").write_text("Y = 1\n")
    (root / "stage.py").write_text(textwrap.dedent("""
        import numpy as np
        from . import helpers
        from mypkg.deep import X

        def run(x: dict) -> dict:
            return {"y": np.asarray(helpers.h() + X)}
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield root
    for m in [m for m in sys.modules if m.startswith("mypkg")]:
        del sys.modules[m]
    stageapi.code_digest.cache_clear()


def digest():
    stageapi.code_digest.cache_clear()
    return stageapi.code_digest("mypkg.stage:run")


def test_digest_covers_local_imports_only(pkg):
    d0, files = digest()
    mods = {m for m, _ in files}
    assert {"mypkg.stage", "mypkg.helpers", "mypkg.deep"} <= mods
    assert "mypkg.other" not in mods and not any(m.startswith("numpy") for m in mods)
    (pkg / "other.py").write_text("Y = 2\n")
    assert digest()[0] == d0  # an unrelated module does not re-key the stage
    (pkg / "deep.py").write_text("X = 2\n")
    d1, files1 = digest()
    assert d1 != d0 and dict(files1)["mypkg.deep"] != dict(files)["mypkg.deep"]


def test_describe_reads_the_signature(pkg):
    from pydantic import BaseModel

    (pkg / "p.py").write_text(textwrap.dedent("""
        from pydantic import BaseModel
        from doughbuild.stage import StageParams
        class P(StageParams):
            a: int = 1
        class Loose(BaseModel):
            a: int = 1
        def f(cloud: dict, other: dict = None, *, params: P, seed: int = 0) -> dict:
            return {}
        def g(cloud, params):
            return {}
        def loose(cloud, params: Loose):
            return {}
        def typo(cloud: "Dikt", params: P):
            return {}
    """))
    d = stageapi.describe("mypkg.p:f")
    assert d.inputs == ("cloud", "other") and d.optional == {"other"} and d.wants_seed and not d.wants_partition
    assert issubclass(d.params_model, BaseModel)
    with pytest.raises(stageapi.StageLoadError, match="pydantic model"):
        stageapi.describe("mypkg.p:g")
    with pytest.raises(stageapi.StageLoadError, match="has no function 'h'"):
        stageapi.describe("mypkg.p:h")
    with pytest.raises(stageapi.StageLoadError, match="Loose allows unknown keys"):
        stageapi.describe("mypkg.p:loose")
    # A broken annotation is reported as what it is, not as a missing params model.
    with pytest.raises(stageapi.StageLoadError, match="NameError: name 'Dikt' is not defined"):
        stageapi.describe("mypkg.p:typo")


def test_digest_imports_nothing(pkg):
    """The digest reads files: a package's __init__ (SciPy, Open3D in stages.lib) never runs,
    yet the modules under it are found, and imports in function bodies and branches count."""
    heavy = pkg / "heavy"
    heavy.mkdir()
    (heavy / "__init__.py").write_text("raise RuntimeError('imported')\n")
    (heavy / "kernel.py").write_text("K = 1\n")
    (heavy / "lazy.py").write_text("L = 1\n")
    (pkg / "stage2.py").write_text(textwrap.dedent("""
        from mypkg.heavy import kernel

        def run(x: dict) -> dict:
            try:
                if x:
                    from .heavy import lazy
            except ImportError:
                import mypkg.deep
            return {}
    """))
    stageapi.code_digest.cache_clear()
    d0, files = stageapi.code_digest("mypkg.stage2:run")
    assert {m for m, _ in files} == {"mypkg.stage2", "mypkg.heavy", "mypkg.heavy.kernel", "mypkg.heavy.lazy",
                                     "mypkg.deep"}
    assert not any(m.startswith("mypkg") for m in sys.modules)
    (heavy / "lazy.py").write_text("L = 2\n")
    stageapi.code_digest.cache_clear()
    assert stageapi.code_digest("mypkg.stage2:run")[0] != d0


def test_a_function_reference_that_names_no_module_or_a_failing_one_is_a_load_error(tmp_path, monkeypatch):
    import pytest

    from doughbuild.stageapi import StageLoadError, import_function

    monkeypatch.syspath_prepend(str(tmp_path))
    (tmp_path / "raises_at_import_mod.py").write_text("raise RuntimeError('no calibration table')\n")
    for ref, said in ((":", "is not 'module:function'"), ("mod:", "is not 'module:function'"),
                      (":fn", "is not 'module:function'"), (".rel:fn", "cannot import module '.rel'"),
                      ("raises_at_import_mod:fn", "RuntimeError: no calibration table")):
        with pytest.raises(StageLoadError, match=said.replace(".", r"\.").replace("(", r"\(")):
            import_function(ref)
