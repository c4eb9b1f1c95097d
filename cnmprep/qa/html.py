"""Static HTML pages of the QA report: no network access, a small inline script, lazily loaded images.

The pages are jinja2 templates (``cnmprep/qa/templates``) rendered with autoescaping: every value from a
shard or a stats file is text, never markup; links go through :func:`cnmprep.names.relative_link`.

Every page's script records image loading on ``<body>``: ``data-images-total``, ``data-images-loaded`` and
``data-images-broken`` (updated as images load or fail), so a headless browser can check that a page renders.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import math
from typing import Any

import jinja2
from markupsafe import Markup

from cnmprep.names import relative_link

STYLE = """
body { font-family: sans-serif; margin: 1.2em; color: #222; }
table { border-collapse: collapse; font-size: 13px; }
th, td { border: 1px solid #ccc; padding: 3px 7px; text-align: right; }
th { background: #eee; cursor: pointer; user-select: none; }
td.name, th.name { text-align: left; }
tr.flagged td { background: #fde8e8; }
img.thumb { height: 120px; }
figure img, h2 + img { max-width: 100%; height: auto; }
.flag { color: #b00; }
figure { margin: 0.8em 0; }
figcaption { font-size: 12px; color: #444; }
"""

SCRIPT = """
(function () {
  var body = document.body, imgs = Array.prototype.slice.call(document.images);
  var loaded = 0, broken = 0;
  function mark() {
    body.dataset.imagesTotal = imgs.length;
    body.dataset.imagesLoaded = loaded;
    body.dataset.imagesBroken = broken;
  }
  imgs.forEach(function (img) {
    if (img.complete && img.naturalWidth > 0) { loaded += 1; }
    else if (img.complete && img.getAttribute('src')) { broken += 1; }
    else {
      img.addEventListener('load', function () { loaded += 1; mark(); });
      img.addEventListener('error', function () { broken += 1; mark(); });
    }
  });
  mark();
  document.querySelectorAll('table.sortable').forEach(function (table) {
    table.querySelectorAll('th').forEach(function (th, col) {
      th.addEventListener('click', function () {
        var tbody = table.tBodies[0], rows = Array.prototype.slice.call(tbody.rows);
        var asc = th.dataset.order !== 'asc';
        th.dataset.order = asc ? 'asc' : 'desc';
        rows.sort(function (a, b) {
          var x = a.cells[col].dataset.value, y = b.cells[col].dataset.value;
          var nx = parseFloat(x), ny = parseFloat(y);
          var cmp = (isNaN(nx) || isNaN(ny)) ? String(x).localeCompare(String(y)) : nx - ny;
          return asc ? cmp : -cmp;
        });
        rows.forEach(function (r) { tbody.appendChild(r); });
      });
    });
  });
})();
"""


SCRIPT_HASH = "sha256-" + base64.b64encode(hashlib.sha256(SCRIPT.encode()).digest()).decode()
CONTENT_SECURITY_POLICY = (f"default-src 'none'; img-src 'self' file: data:; style-src 'unsafe-inline'; "
                           f"script-src '{SCRIPT_HASH}'; base-uri 'none'; form-action 'none'")
"""Every page's policy: no network, images from the report's own folder, and no script but the page's own
(by hash), so neither markup nor a ``javascript:`` link that reached a page could run."""


@functools.lru_cache(maxsize=1)
def _environment() -> jinja2.Environment:
    env = jinja2.Environment(loader=jinja2.PackageLoader("cnmprep.qa", "templates"), autoescape=True,
                             undefined=jinja2.StrictUndefined, keep_trailing_newline=True)
    env.globals.update(fmt=_fmt, link=_link, describe=_describe, columns=COLUMNS, csp=Markup(CONTENT_SECURITY_POLICY),
                       style=Markup(STYLE), script=Markup(SCRIPT))
    return env


def _render(template: str, **values: Any) -> str:
    return _environment().get_template(template).render(**values)


def _page(title: str, body: str) -> str:
    """A page around ``body``, which is trusted markup (tests build probe pages with it)."""
    return _render("page.html", title=title, body=Markup(body))


def _link(target: str) -> str:
    """A relative link the report built itself (see :func:`cnmprep.names.relative_link`); escaped by the template."""
    return relative_link(target)


def _fmt(value: Any, digits: int = 3) -> tuple[str, str]:
    """(shown text, sort value) of a table cell; the template escapes both."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-", ""
    if isinstance(value, float):
        return f"{value:.{digits}g}", repr(value)
    return str(value), str(value)


def _describe(metrics: dict[str, Any]) -> str:
    return ", ".join(f"{k} {_fmt(v)[0]}" for k, v in metrics.items())


COLUMNS = (("scan", "scan"), ("dataset", "dataset"), ("frames", "frames"), ("sampled", "sampled"),
           ("invalid_poses", "invalid poses"), ("flagged", "flagged frames"), ("planar_coverage", "planar coverage"),
           ("planes_per_frame", "planes / frame"), ("valid_depth", "valid depth"),
           ("plane_residual_mm", "plane residual [mm]"), ("cnm_local_angle_deg", "CNM vs local [deg]"))


def index_html(rows: list[dict[str, Any]]) -> str:
    """The report's front page: one sortable row per scan (failed scans show their error)."""
    return _render("index.html", title="QA report", rows=rows)


def scan_html(stats: dict[str, Any], summary: dict[str, Any]) -> str:
    """The page of one scan: statistics, flagged frames first, histograms, contact sheet, every panel."""
    frames = sorted(stats["frames"], key=lambda f: (not f["flags"], f["position"]))
    return _render("scan.html", title=f"QA {stats['scan']}", stats={"ply": [], "histograms_all": False, **stats},
                   summary=summary, frames=frames, flagged=[f for f in frames if f["flags"]])
