"""Static HTML pages of the QA report: no network access, a small inline script, lazily loaded images.

Every page's script records image loading on ``<body>``: ``data-images-total``, ``data-images-loaded`` and
``data-images-broken`` (updated as images load or fail), so a headless browser can check that a page renders.
"""

from __future__ import annotations

import base64
import hashlib
import html
import math
from typing import Any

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


def _page(title: str, body: str) -> str:
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta http-equiv=\"Content-Security-Policy\" content=\"{CONTENT_SECURITY_POLICY}\">"
            f"<title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style></head>\n<body>\n{body}\n<script>{SCRIPT}</script>\n</body></html>\n")


def _link(target: str) -> str:
    """An attribute-safe relative link the report built itself (see :func:`cnmprep.names.relative_link`)."""
    return html.escape(relative_link(target))


def _fmt(value: Any, digits: int = 3) -> tuple[str, str]:
    """(shown text, sort value) of a table cell."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-", ""
    if isinstance(value, float):
        return f"{value:.{digits}g}", repr(value)
    return html.escape(str(value)), html.escape(str(value))


COLUMNS = (("scan", "scan"), ("dataset", "dataset"), ("frames", "frames"), ("sampled", "sampled"),
           ("invalid_poses", "invalid poses"), ("flagged", "flagged frames"), ("planar_coverage", "planar coverage"),
           ("planes_per_frame", "planes / frame"), ("valid_depth", "valid depth"),
           ("plane_residual_mm", "plane residual [mm]"), ("cnm_local_angle_deg", "CNM vs local [deg]"))


def index_html(rows: list[dict[str, Any]]) -> str:
    """The report's front page: one sortable row per scan (failed scans show their error)."""
    head = "".join(f"<th class=\"{'name' if k in ('scan', 'dataset') else ''}\">{html.escape(t)}</th>"
                   for k, t in COLUMNS) + "<th class=\"name\">contact sheet</th>"
    lines = []
    for row in rows:
        if row.get("status") == "failed":
            lines.append(f"<tr class=\"flagged\"><td class=\"name\" data-value=\"{html.escape(row['scan'])}\">"
                         f"{html.escape(row['scan'])}</td><td class=\"name\" colspan=\"{len(COLUMNS)}\">failed: "
                         f"{html.escape(row.get('error', ''))}</td></tr>")
            continue
        cells = []
        for key, _ in COLUMNS:
            text, value = _fmt(row.get(key))
            if key == "scan":
                text = f"<a href=\"{_link(row['page'])}\">{text}</a>"
            cls = " class=\"name\"" if key in ("scan", "dataset") else ""
            cells.append(f"<td{cls} data-value=\"{value}\">{text}</td>")
        cells.append(f"<td class=\"name\" data-value=\"\"><a href=\"{_link(row['page'])}\"><img class=\"thumb\" "
                     f"loading=\"lazy\" src=\"{_link(row['thumbnail'])}\" alt=\"contact sheet of "
                     f"{html.escape(row['scan'])}\"></a></td>")
        cls = " class=\"flagged\"" if row.get("flagged") or row.get("invalid_poses") else ""
        lines.append(f"<tr{cls}>{''.join(cells)}</tr>")
    body = (f"<h1>QA report</h1><p>{len(rows)} scans. Click a column to sort; rows with flagged frames or invalid "
            f"poses are shaded. Colour mappings: see docs/qa.md (normals RGB = (1 - n)/2, TURBO for depth and "
            f"angles, grey checkerboard = invalid).</p>\n<table class=\"sortable\"><thead><tr>{head}</tr></thead>"
            f"<tbody>\n" + "\n".join(lines) + "\n</tbody></table>")
    return _page("QA report", body)


def scan_html(stats: dict[str, Any], summary: dict[str, Any]) -> str:
    """The page of one scan: statistics, flagged frames first, histograms, contact sheet, every panel."""
    scan = html.escape(stats["scan"])
    frames = sorted(stats["frames"], key=lambda f: (not f["flags"], f["position"]))
    flagged = [f for f in frames if f["flags"]]
    facts = "".join(f"<tr><th class=\"name\">{html.escape(t)}</th><td>{_fmt(summary.get(k))[0]}</td></tr>"
                    for k, t in COLUMNS[1:])
    flag_items = "".join(f"<li><a href=\"#f{f['frame_id']}\">frame {f['frame_id']}</a>: "
                         f"<span class=\"flag\">{html.escape('; '.join(f['flags']))}</span></li>" for f in flagged)
    figures = []
    for f in frames:
        m = f["metrics"]
        desc = ", ".join(f"{k} {_fmt(v)[0]}" for k, v in m.items())
        flag = f" <span class=\"flag\">[{html.escape('; '.join(f['flags']))}]</span>" if f["flags"] else ""
        figures.append(f"<figure id=\"f{f['frame_id']}\"><img loading=\"lazy\" src=\"{_link(f['panel'])}\" "
                       f"alt=\"panel of frame {f['frame_id']}\"><figcaption>frame {f['frame_id']}{flag}: "
                       f"{html.escape(desc)}</figcaption></figure>")
    plys = "".join(f"<li><a href=\"{_link(p)}\">{html.escape(p)}</a></li>" for p in stats.get("ply", []))
    body = (f"<p><a href=\"../index.html\">all scans</a></p><h1>{scan}</h1>\n"
            f"<table>{facts}</table>\n<p>Depth colour range {stats['depth_range_m'][0]:g} - "
            f"{stats['depth_range_m'][1]:g} m.</p>"
            f"<h2>Flagged frames ({len(flagged)})</h2><ul>{flag_items or '<li>none</li>'}</ul>\n"
            f"<h2>Statistics over sampled frames</h2><img loading=\"lazy\" src=\"histograms.png\" alt=\"histograms\">\n"
            + ("<h2>Shard statistics over all frames</h2><img loading=\"lazy\" src=\"histograms_all.png\" "
               "alt=\"histograms over all frames\">\n" if stats.get("histograms_all") else "")
            + "<h2>Contact sheet</h2><img loading=\"lazy\" src=\"contact_sheet.jpg\" alt=\"contact sheet\">\n"
            + (f"<h2>Point clouds</h2><ul>{plys}</ul>" if plys else "")
            + "<h2>Panels (flagged first)</h2><p>colour | depth | local normals | planes | CNM | angle</p>\n"
            + "\n".join(figures))
    return _page(f"QA {stats['scan']}", body)
