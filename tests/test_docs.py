"""The documentation: it builds strictly, and what it shows comes from the code and the data.

The site is built once for the module (``mkdocs build --strict`` into a temporary folder, as
``make docs`` builds it into site/): a broken link or anchor, a page missing from the nav or
listed without a file, a docstring griffe cannot read, an unknown ``<!-- softarm:... -->``
marker or a result no page shows fails the build, and any warning fails the test. Then:

- the HTTP API page holds every operation of the console's OpenAPI document, and no
  hand-written route table;
- every results table on the experiments page is :func:`scripts.results.render` of its
  committed summary (none is typed), every entry of ``RESULTS`` has a summary made for it,
  the thesis's numbers in the summaries are those of the experiments' files today, and the
  rendering agrees with the table ``softarm experiment`` prints for a fresh run;
- the screenshots the walk-through test takes are committed (``make screenshots``), and every
  image and relative link of the README and the docs exists.
"""

from __future__ import annotations

import html
import os
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import pytest
import yaml

from conftest import REPO_ROOT
from test_browser import chromium  # noqa: F401 - the shared Chromium fixture
from test_browser_walkthrough import SCREENSHOTS

if str(REPO_ROOT) not in sys.path:  # scripts/ is the checkout's, not an installed package
    sys.path.insert(0, str(REPO_ROOT))
from scripts import results  # noqa: E402
from scripts.docs_hooks import MARKER, openapi_document  # noqa: E402

DOCS = REPO_ROOT / "docs"


class _Cells(HTMLParser):
    """The text of every ``<td>`` of a page, in order, and of its ``<h4>`` headings."""

    def __init__(self) -> None:
        super().__init__()
        self.cells: list[str] = []
        self.headings: list[str] = []
        self._into: list[str] | None = None
        self._text = ""

    def handle_starttag(self, tag: str, attrs) -> None:
        if tag in ("td", "h4"):
            self._into, self._text = (self.cells if tag == "td" else self.headings), ""

    def handle_endtag(self, tag: str) -> None:
        if tag in ("td", "h4") and self._into is not None:
            self._into.append(" ".join(self._text.replace("\u00b6", "").split()))
            self._into = None

    def handle_data(self, data: str) -> None:
        if self._into is not None:
            self._text += data


def _parse(path: Path) -> _Cells:
    parser = _Cells()
    parser.feed(path.read_text())
    return parser


def _nav_pages(nav) -> list[str]:
    pages = []
    for item in nav:
        for value in item.values() if isinstance(item, dict) else [item]:
            pages += _nav_pages(value) if isinstance(value, list) else [value]
    return pages


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The site, built strictly, as ``make docs`` builds it."""
    out = tmp_path_factory.mktemp("site")
    built = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                           cwd=REPO_ROOT, capture_output=True, text=True, timeout=600,
                           env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    log = built.stdout + built.stderr
    assert built.returncode == 0, log[-5000:]
    assert "WARNING" not in log, log
    return out


def test_every_page_of_the_nav_is_built(site: Path) -> None:
    config = yaml.safe_load((REPO_ROOT / "mkdocs.yml").read_text())
    pages = _nav_pages(config["nav"])
    assert len(pages) >= 14 and "getting-started.md" in pages and "architecture.md" in pages
    for page in pages:
        built = site / ("index.html" if page == "index.md" else page.removesuffix(".md").removesuffix("/index")
                        + "/index.html")
        assert built.is_file(), f"{page} was not built ({built})"


def test_the_http_api_page_is_the_served_openapi_document(site: Path) -> None:
    doc = openapi_document()
    headings = set(_parse(site / "http-api" / "index.html").headings)
    operations = [f"{method.upper()} {path}" for path, item in doc["paths"].items() for method in item]
    assert len(operations) > 40
    missing = [op for op in operations if op not in headings]
    assert not missing, f"operations the HTTP API page does not show: {missing}"
    source = (DOCS / "http-api.md").read_text()
    assert "<!-- softarm:http-api -->" in source
    assert not re.search(r"^\| `(GET|PUT|POST|PATCH|DELETE) /", source, re.MULTILINE)  # no typed route table
    for schema in doc["components"]["schemas"]:
        assert schema in headings


def _table_cells(markdown: str) -> list[str]:
    """The body cells of every Markdown table in ``markdown``, as the site renders their text."""
    cells = []
    for line in markdown.splitlines():
        if line.startswith("|") and not re.fullmatch(r"\|(-+\|)+", line) and not line.startswith("| controller |") \
                and not line.startswith("| method |"):
            cells += [html.unescape(c.strip().replace("\\|", "|")) for c in line.strip("|").split(" | ")]
    return [" ".join(c.split()) for c in cells]


def test_every_results_table_is_rendered_from_its_summary(site: Path) -> None:
    source = (DOCS / "experiments.md").read_text()
    assert not re.search(r"^\|.*\d", source, re.MULTILINE)  # no typed table of numbers
    slugs = [m["arg"] for m in MARKER.finditer(source) if m["name"] == "results"]
    assert sorted(slugs) == sorted(r.slug for r in results.RESULTS)
    page = _parse(site / "experiments" / "index.html").cells
    joined = "\n".join(page)
    for slug in slugs:
        expected = _table_cells(results.render(results.load_summary(slug)))
        assert expected and "\n".join(expected) in joined, f"{slug}: the page's table is not the summary's"


def test_the_summaries_are_of_the_published_runs_and_todays_thesis_numbers() -> None:
    from console.experiments.schema import load_experiment

    assert sorted(p.stem for p in (DOCS / "results").glob("*.json")) == sorted(r.slug for r in results.RESULTS)
    for entry in results.RESULTS:
        summary = results.load_summary(entry.slug)
        assert (summary["experiment"], summary["overrides"], summary["title"], summary["command"]) == (
            entry.experiment, list(entry.overrides), entry.title, entry.command), entry.slug
        experiment = load_experiment(entry.experiment, list(entry.overrides))
        doc = {"thesis": experiment.thesis.model_dump(), "goal_kind": experiment.goal.kind,
               "runs": [{"payload_kg": experiment.plant.payload_kg}]}
        for run in summary["runs"]:
            thesis = results.thesis_values(doc, {"label": run["label"], "controller": run["controller"]}) \
                if entry.thesis else {}
            for link, values in run["links"].items():
                for metric, (_, theirs) in values.items():
                    assert theirs == thesis.get((int(link), metric)), (entry.slug, run["label"], link, metric)


def test_the_rendering_agrees_with_the_table_an_experiment_prints(tmp_path: Path) -> None:
    from console.experiments.runner import format_table, run_experiment
    from console.experiments.schema import load_experiment

    entry = results.result("king-louie-mrac")  # rows of the thesis to print beside ours
    experiment = load_experiment(entry.experiment, ["duration_s=2", "adaptation.warmup_s=0", "goal.hold_s=1"])
    experiment = experiment.model_copy(update={"controllers": experiment.controllers[:2]})  # nominal, integrator
    doc = run_experiment(experiment, tmp_path, record=False, plots=False)
    printed = format_table(doc).splitlines()
    summary = results.summarize(entry, doc)
    rendered = results.render(summary)
    assert any("(" in cell for cell in _table_cells(rendered))  # the thesis's numbers beside ours
    for run in summary["runs"]:
        for link, values in run["links"].items():
            (line,) = [ln for ln in printed if ln.startswith(run["label"]) and ln.split()[1] == link]
            row = next(r for r in rendered.splitlines() if r.startswith(f"| {run['label']} | {link} |"))
            for metric, (ours, theirs) in values.items():
                cell = results.fmt(ours) + (f" ({results.fmt(theirs)})" if theirs is not None else "")
                assert cell in line, (metric, cell, line)
                assert f"| {cell} |" in row, (metric, cell, row)


def test_the_committed_screenshots_and_every_linked_file_exist() -> None:
    images = DOCS / "images"
    for name in SCREENSHOTS:
        path = images / name
        assert path.is_file(), f"{path} is missing: run `make screenshots`"
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000
    referenced = set()
    for md in [REPO_ROOT / "README.md", *DOCS.rglob("*.md")]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", md.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            path = (md.parent / target).resolve()
            assert path.exists(), f"{md.relative_to(REPO_ROOT)} links to {target}, which does not exist"
            referenced.add(path)
    unused = [p.name for p in images.iterdir() if p.resolve() not in referenced]
    assert not unused, f"images no page shows: {unused}"


def test_the_readme_is_one_page_that_points_into_the_docs() -> None:
    readme = (REPO_ROOT / "README.md").read_text()
    assert len(readme) < 8_000, f"README.md is {len(readme)} characters: the manual belongs in docs/"
    for command in ("make serve", "make test", "make docs"):
        assert command in readme
    linked_pages = set(re.findall(r"\]\(docs/([^)#]+\.md)", readme))
    config = yaml.safe_load((REPO_ROOT / "mkdocs.yml").read_text())
    assert linked_pages and linked_pages <= set(_nav_pages(config["nav"]))


@pytest.mark.browser
def test_the_getting_started_and_http_api_pages_render_in_chromium(site: Path, chromium, artifacts_dir: Path) -> None:  # noqa: F811
    """The built site as a reader sees it (Chromium, from the files): the getting-started page with
    its walk's screenshots loaded, the HTTP API page with the e-stop's operation. Screenshots:
    test-artifacts/docs/getting-started.png and http-api.png."""
    shots = artifacts_dir / "docs"
    shots.mkdir(exist_ok=True)
    page = chromium.new_page(viewport={"width": 1280, "height": 1400})
    try:
        page.goto((site / "getting-started" / "index.html").as_uri())
        assert page.locator("article h1").first.inner_text().rstrip("\u00b6") == "Getting started"
        images = page.locator("article img")
        assert images.count() >= len(SCREENSHOTS)
        for i in range(images.count()):  # each screenshot of the walk is there and decoded
            assert images.nth(i).evaluate("img => img.complete && img.naturalWidth > 0"), images.nth(i).get_attribute("src")
        page.screenshot(path=str(shots / "getting-started.png"))

        page.goto((site / "http-api" / "index.html").as_uri())
        assert page.locator("article h1").first.inner_text().rstrip("\u00b6") == "The HTTP API"
        estop = page.locator("article h4", has_text="POST /api/estop").first
        estop.scroll_into_view_if_needed()
        assert estop.is_visible()
        page.goto((site / "http-api" / "index.html").as_uri())  # the page's top for the screenshot
        page.screenshot(path=str(shots / "http-api.png"))
    finally:
        page.close()
    for name in ("getting-started.png", "http-api.png"):
        assert (shots / name).stat().st_size > 20_000, name
