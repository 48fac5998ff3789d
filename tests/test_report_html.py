"""OUT/report.html (usvx.io.report_html, README "Outputs") opened in a real headless browser
(Debian's chromium-headless-shell, which .ci/run installs): every image decodes at its PNG's own
size, every table has its rows, nothing is loaded from outside the file, and a sweep's summary
sorts by a click on a column's head. Skips with one line where no browser is installed; fails under CI."""
import base64
import html
import json
import os
import re
import shutil
import struct
import subprocess

import pandas as pd
import pytest
import yaml

from conftest import ROOT, unavailable, usvx_in_process

BROWSERS = ("chromium-headless-shell", "chromium", "chromium-browser", "google-chrome")

# injected into a copy of the page: on load, what the browser made of it, as JSON in <pre id="usvx-check">
CHECK = """<script>
window.addEventListener('load', function () {
  var out = {images: [], tables: [], resources: performance.getEntriesByType('resource').map(function (r) { return r.name; })};
  Array.prototype.forEach.call(document.images, function (i) {  // 'load' waits for every image
    var c = document.createElement('canvas'), last = -1;
    c.width = i.naturalWidth; c.height = i.naturalHeight;
    if (i.naturalWidth) {  // the alpha of the last row's middle pixel: a PNG decoded to its end is opaque there
      c.getContext('2d').drawImage(i, 0, 0);
      last = c.getContext('2d').getImageData(i.naturalWidth >> 1, i.naturalHeight - 1, 1, 1).data[3];
    }
    out.images.push({alt: i.alt, complete: i.complete, lastRowAlpha: last, width: i.naturalWidth, height: i.naturalHeight});
  });
  Array.prototype.forEach.call(document.querySelectorAll('table'), function (t) {
    out.tables.push({id: t.id, rows: t.tBodies.length ? t.tBodies[0].rows.length : 0});
  });
  var summary = document.getElementById('summary');
  if (summary) {
    var heads = Array.prototype.map.call(summary.tHead.rows[0].cells, function (c) { return c.textContent; });
    var col = heads.indexOf(COLUMN), th = summary.tHead.rows[0].cells[col];
    function column() { return Array.prototype.map.call(summary.tBodies[0].rows, function (r) { return r.cells[col].textContent; }); }
    th.click(); out.ascending = column();
    th.click(); out.descending = column();
  }
  var pre = document.createElement('pre'); pre.id = 'usvx-check'; pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});
</script>"""


def browser() -> str:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    unavailable("no headless Chromium to open report.html in: apt-get install chromium-headless-shell")


@pytest.fixture(scope="module")
def chrome() -> str:
    """The browser, looked for before any run is made for it."""
    return browser()


def open_in_browser(page, tmp_path, column: str = "iae") -> dict:
    """Load a copy of page (with CHECK before </body>) in headless Chromium; what CHECK found."""
    text = page.read_text()
    assert text.count("</body>") == 1
    copy = tmp_path / "checked.html"
    copy.write_text(text.replace("</body>", CHECK.replace("COLUMN", json.dumps(column)) + "</body>"))
    res = subprocess.run([browser(), "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=20000",
                          f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom", copy.as_uri()],
                         capture_output=True, text=True, timeout=180, env={**os.environ, "HOME": str(tmp_path)})
    found = re.search(r'<pre id="usvx-check">(.*?)</pre>', res.stdout, re.S)
    assert found, f"the browser produced no check (exit {res.returncode}): {res.stderr[-2000:]}"
    return json.loads(html.unescape(found.group(1)))


def embedded(page) -> list[bytes]:
    """The PNGs embedded in page, decoded from their data: URIs."""
    return [base64.b64decode(d) for d in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page.read_text())]


def png_size(path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk."""
    data = path.read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def _usvx(*args, cwd):
    return usvx_in_process(*args, cwd=cwd, env={"MPLBACKEND": "Agg"})


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("html_run")
    res = _usvx("run", ROOT / "scenarios" / "paper.yaml", "--out", tmp / "paper", "--plots", "-q", cwd=tmp)
    assert res.returncode == 0, res.stderr
    return tmp / "paper"


@pytest.fixture(scope="module")
def sweep_folder(tmp_path_factory):
    """sweep_controllers.yaml's controller axis on paper.yaml alone, 4 s long (five points, seconds)."""
    tmp = tmp_path_factory.mktemp("html_sweep")
    base = yaml.safe_load((ROOT / "scenarios" / "paper.yaml").read_text())
    base["simulation"]["duration"] = 4.0
    (tmp / "paper.yaml").write_text(yaml.safe_dump(base, sort_keys=False))
    sweep = yaml.safe_load((ROOT / "scenarios" / "sweep_controllers.yaml").read_text())
    sweep["base"] = ["paper.yaml"]
    (tmp / "s.yaml").write_text(yaml.safe_dump(sweep, sort_keys=False))
    res = _usvx("sweep", tmp / "s.yaml", "--out", tmp / "out", "--workers", "2", cwd=tmp)
    assert res.returncode == 0, res.stderr
    return tmp / "out"


def test_run_page_is_self_contained_and_loads_every_image(chrome, run_folder, tmp_path):
    page = run_folder / "report.html"
    text = page.read_text()
    assert not re.search(r'(src|href)="(?!data:)', text)  # nothing from outside the file
    metrics = json.loads((run_folder / "metrics.json").read_text())
    assert f"{metrics['iae']:.6g}" in text and metrics["provenance"]["command"] in html.unescape(text)
    assert html.escape((run_folder / "scenario.resolved.yaml").read_text()) in text
    got = open_in_browser(page, tmp_path)
    pngs = sorted((run_folder / "plots").glob("*.png"))
    assert len(pngs) >= 5 and [i["alt"] for i in got["images"]] == [p.stem for p in pngs]
    assert embedded(page) == [p.read_bytes() for p in pngs]  # each plot whole
    for img, png in zip(got["images"], pngs):
        assert img["complete"] and img["lastRowAlpha"] == 255 and (img["width"], img["height"]) == png_size(png), img
    assert len(got["tables"]) == 2 and all(t["rows"] > 5 for t in got["tables"]), got["tables"]  # metrics, provenance
    assert not [r for r in got["resources"] if not r.startswith("data:")], got["resources"]


def test_sweep_page_sorts_its_summary_and_loads_its_plots(chrome, sweep_folder, tmp_path):
    page = sweep_folder / "report.html"
    df = pd.read_parquet(sweep_folder / "summary.parquet")
    got = open_in_browser(page, tmp_path, "iae")
    pngs = sorted((sweep_folder / "plots").glob("*.png"))
    assert pngs and [i["alt"] for i in got["images"]] == [p.stem for p in pngs]
    assert embedded(page) == [p.read_bytes() for p in pngs]
    for img, png in zip(got["images"], pngs):
        assert img["complete"] and img["lastRowAlpha"] == 255 and (img["width"], img["height"]) == png_size(png), img
    summary = next(t for t in got["tables"] if t["id"] == "summary")
    assert summary["rows"] == len(df) == 5
    expect = sorted(df.iae)
    assert [float(x) for x in got["ascending"]] == pytest.approx(expect, rel=1e-5)
    assert [float(x) for x in got["descending"]] == pytest.approx(expect[::-1], rel=1e-5)
    assert not [r for r in got["resources"] if not r.startswith("data:")], got["resources"]


def test_the_page_is_written_without_plots_and_by_report(sweep_folder, run_folder, tmp_path):
    res = _usvx("run", ROOT / "scenarios" / "paper.yaml", "--out", tmp_path / "p", "--no-plots", "-q",
                "--set", "simulation.duration=1", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    text = (tmp_path / "p" / "report.html").read_text()
    assert "No plots" in text and "<img" not in text
    res = _usvx("run", ROOT / "scenarios" / "paper.yaml", "--out", tmp_path / "p", "--no-plots", "-q",
                "--set", "simulation.duration=1", cwd=tmp_path)  # the page is a run's file: the folder is replaced
    assert res.returncode == 0, res.stderr
    (sweep_folder / "report.html").unlink()
    res = _usvx("report", sweep_folder, "--no-plots", cwd=tmp_path)
    assert res.returncode == 0 and (sweep_folder / "report.html").is_file(), res.stderr
