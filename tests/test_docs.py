"""The documentation: the MkDocs site builds without a warning (the API reference included,
by static analysis of the docstrings), and the README's links point at files that exist."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytest.importorskip("mkdocs", reason="the docs extra: pip install '.[docs]'")


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The site built by ``mkdocs build --strict`` (any warning fails the build)."""
    out = tmp_path_factory.mktemp("docs") / "site"
    # the theme's notice about MkDocs 2 is printed, not logged; keep it out of the output
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(ROOT / "mkdocs.yml"),
         "-d", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out


def test_the_site_builds_with_every_page(site: Path):
    for page in ("index", "usage", "conventions", "qps", "scenario", "log", "vehicle",
                 "design-choices", "results", "robustness", "speed", "ros", "development"):
        path = site / ("index.html" if page == "index" else f"{page}/index.html")
        assert path.is_file(), page


def test_the_api_reference_is_generated_from_the_docstrings(site: Path):
    html = (site / "api" / "controller" / "index.html").read_text(encoding="utf-8")
    # the module's heading and a class of it, with a parameter from its numpydoc section
    assert 'id="auvctl.controller.velocity_mpc"' in html
    assert 'id="auvctl.controller.velocity_mpc.VelocityFormMPC"' in html
    assert "scheduling_iterations" in html


def test_the_figures_are_on_the_pages(site: Path):
    html = (site / "results" / "index.html").read_text(encoding="utf-8")
    for png in re.findall(r'src="([^"]+\.png)"', html):
        assert (site / "results" / png).resolve().is_file(), png
    assert "case1_errors_proposed_vs_baseline.png" in html


def test_the_readme_links_resolve():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    links = [t for t in re.findall(r"\]\(([^)\s]+)\)", text) if "://" not in t]
    assert links, "the README links to the documentation pages"
    for target in links:
        path = target.split("#", 1)[0]
        assert (ROOT / path).exists(), target


def test_the_readme_python_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]):
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert len(blocks) == 1
    monkeypatch.chdir(tmp_path)  # it writes outputs/run.h5 where it runs
    exec(compile(blocks[0], "README.md", "exec"), {})
    assert (tmp_path / "outputs" / "run.h5").is_file()
    # the last line it prints is docking_error_x of a 60-s run of Case 2, Test 2: the mean
    # |x error| over its last 30 s, while the reference still moves at 0.25 m/s along the
    # first line, so the vehicle lags it by tenths of a metre (not docked, not diverged)
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert 0.1 < float(last) < 1.0
