"""The example gallery (``examples/plot_*.py``): valid sphinx-gallery sources, and each runs in smoke mode.

Each script is run in a subprocess with ``--smoke --out DIR`` (tiny settings) and must exit 0 and
write at least one PNG or GIF. Two scripts run at a time, single-threaded each, so the whole file
stays within about a minute on two cores.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # end-to-end runs of the commands

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "examples").glob("plot_*.py"))
IDS = [p.stem for p in EXAMPLES]
TIMEOUT_S = 240


def test_there_are_examples():
    assert len(EXAMPLES) >= 5, EXAMPLES
    assert (ROOT / "examples" / "README.rst").is_file(), "sphinx-gallery needs examples/README.rst"


@pytest.mark.parametrize("path", EXAMPLES, ids=IDS)
def test_gallery_source_is_valid(path):
    source = path.read_text(encoding="utf-8")
    tree = ast.parse(source, filename=str(path))  # compiles
    compile(tree, str(path), "exec")
    doc = ast.get_docstring(tree, clean=False)
    assert doc, f"{path.name} has no module docstring"
    lines = [line for line in doc.strip("\n").splitlines()]
    assert len(lines) >= 3, f"{path.name}: the docstring needs a title, an underline and a description"
    title, underline = lines[0].strip(), lines[1].strip()
    assert title and set(underline) == {"="} and len(underline) >= len(title), (
        f"{path.name}: the docstring must start with a title underlined with '=' (sphinx-gallery format)")
    assert "--smoke" in source and "TOOLKIT_EXAMPLES_SMOKE" in source and "--out" in source
    assert 'matplotlib.use("Agg")' in source


def _run(path: Path, out: Path) -> tuple[subprocess.CompletedProcess, Path]:
    env = dict(os.environ, MPLBACKEND="Agg", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TOOLKIT_EXAMPLES_SMOKE="1",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("DISPLAY", None)
    proc = subprocess.run([sys.executable, str(path), "--smoke", "--out", str(out)], cwd=str(out.parent), env=env,
                          capture_output=True, text=True, timeout=TIMEOUT_S)
    return proc, out


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory):
    """Run every example once (two at a time); ``{stem: (CompletedProcess, out_dir)}``."""
    base = tmp_path_factory.mktemp("examples")
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = {p.stem: pool.submit(_run, p, base / p.stem) for p in EXAMPLES}
        return {k: f.result() for k, f in futures.items()}


@pytest.mark.parametrize("stem", IDS)
def test_example_runs_in_smoke_mode(smoke_runs, stem):
    proc, out = smoke_runs[stem]
    assert proc.returncode == 0, f"{stem} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    images = [p for p in out.rglob("*") if p.suffix.lower() in (".png", ".gif")]
    assert images, f"{stem} wrote no PNG or GIF to {out}"


def test_docs_sources_are_consistent():
    """The docs build itself is ``make -C docs html`` (a few minutes, not run here); this checks its inputs."""
    docs = ROOT / "docs"
    compile((docs / "conf.py").read_text(encoding="utf-8"), str(docs / "conf.py"), "exec")
    index = (docs / "index.rst").read_text(encoding="utf-8")
    for page in ("auto_examples/index", "numerics", "api"):
        assert page in index, f"docs/index.rst does not link {page}"
    api = (docs / "api.rst").read_text(encoding="utf-8")
    modules = []
    for path in sorted((ROOT / "toolkit").rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = rel.parts
        if any(p.startswith("_") for p in parts) or parts[-1] in ("__init__", "__main__"):
            continue
        modules.append(".".join(parts))
    missing = [m for m in modules if f".. automodule:: {m}\n" not in api]
    assert not missing, f"docs/api.rst lacks: {missing}"
