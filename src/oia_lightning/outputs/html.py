"""A static page to browse predictions: ``oia predict ... --html DIR``.

``DIR/index.html`` and ``DIR/images/<frame>.jpg``: no server, it works opened from disk and as an
MLflow artifact. The page holds every prediction record (the JSONL's, :func:`oia_lightning.outputs.explain.
prediction_record`) and shows a grid of frames with their predicted actions (and, on labelled
frames, whether all four are right); filters by a label (predicted or true) and by right / wrong;
a click opens the frame large with each predicted explanation's strongest evidence box drawn in its
own colour beside its sentence (and, for a model with a global module, the scene cell it leans on
most, shaded). The filters also read the address's fragment, so a link keeps them:
``index.html#label=s_traffic_light&outcome=wrong``.
"""

from __future__ import annotations

import html
import json
import os
from pathlib import Path

import cv2
import numpy as np

from oia_lightning.labels import ACTIONS, EXPLANATIONS
from oia_lightning.outputs.explain import EVIDENCE_COLOURS

IMAGES = "images"
JPEG_QUALITY = 88


def _image_name(file_name: str) -> str:
    return f"{Path(file_name).stem}.jpg"


class Page:
    """The page under construction: :meth:`add` each record (and its image) as it comes, then
    :meth:`write`. Writing again rewrites ``index.html`` with every record so far."""

    def __init__(self, folder: str | os.PathLike[str], title: str = "oia predict") -> None:
        self.folder = Path(folder)
        self.title = title
        self.records: list[dict] = []
        (self.folder / IMAGES).mkdir(parents=True, exist_ok=True)

    def add(self, record: dict, image: np.ndarray | None) -> None:
        """One prediction; ``image`` (H, W, 3) RGB uint8 in the record's pixels, or None (no picture)."""
        entry = {k: v for k, v in record.items() if k != "thresholds"}
        # Explanations decided above another probability than 0.5 (a thresholds file, or a model whose
        # loss weighs them up): the page shows the cut beside the probability.
        cuts = (record.get("thresholds") or {}).get("explanations") or {}
        entry["cuts"] = {k: v for k, v in cuts.items() if v != 0.5}
        if image is not None:
            name = _image_name(record["file_name"])
            ok, jpeg = cv2.imencode(
                ".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
            )
            if ok:
                (self.folder / IMAGES / name).write_bytes(jpeg.tobytes())
                entry["image"] = f"{IMAGES}/{name}"
        self.records.append(entry)

    def write(self) -> Path:
        path = self.folder / "index.html"
        data = json.dumps(
            {
                "records": self.records,
                "colours": EVIDENCE_COLOURS,
                "actions": {a.key: a.sentence for a in ACTIONS},
                "explanations": {e.key: e.sentence for e in EXPLANATIONS},
            },
            allow_nan=False,
        )
        page = _TEMPLATE.replace("__TITLE__", html.escape(self.title)).replace("__DATA__", data.replace("</", "<\\/"))
        tmp = path.with_suffix(".html.tmp")
        tmp.write_text(page, encoding="utf-8")
        tmp.replace(path)  # a reader never sees half a page
        return path


_TEMPLATE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>__TITLE__</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>
body { font: 14px/1.4 system-ui, sans-serif; margin: 0; background: #fafafa; color: #212121; }
header { position: sticky; top: 0; background: #fff; border-bottom: 1px solid #ddd; padding: 8px 16px; z-index: 1; }
header label { margin-right: 16px; } #count { margin-right: 24px; }
#grid { display: grid; grid-template-columns: repeat(auto-fill, minmax(260px, 1fr)); gap: 12px; padding: 16px; }
.card { background: #fff; border: 1px solid #ddd; border-radius: 6px; overflow: hidden; cursor: pointer; }
.card[hidden] { display: none; }
.card img { width: 100%; display: block; }
.card .body { padding: 6px 8px; font-size: 12.5px; }
.badge { float: right; padding: 0 6px; border-radius: 3px; color: #fff; font-size: 11px; }
.right { background: #2e7d32; } .wrong { background: #c62828; } .unlabelled { background: #757575; }
#view { position: fixed; inset: 0; background: rgba(0,0,0,.75); display: none; z-index: 2; overflow: auto; }
#view.open { display: block; }
#panel { background: #fff; margin: 24px auto; max-width: 1200px; padding: 16px; border-radius: 6px; display: flex; gap: 16px; flex-wrap: wrap; }
#figure { position: relative; flex: 1 1 640px; }
#figure img { width: 100%; display: block; }
#figure svg { position: absolute; inset: 0; width: 100%; height: 100%; }
#details { flex: 1 1 320px; }
.swatch { display: inline-block; width: 10px; height: 10px; margin-right: 6px; border: 2px dashed; }
.tp { color: #2e7d32; } .fp { color: #c62828; } .fn { color: #9e9e9e; }
</style></head><body>
<header>
 <strong>__TITLE__</strong> &middot; <span id="count"></span>
 <label>label <select id="label"><option value="">any</option></select></label>
 <label>outcome <select id="outcome"><option value="">all</option><option value="right">right (all four actions)</option>
   <option value="wrong">wrong</option></select></label>
</header>
<div id="grid"></div>
<div id="view"><div id="panel"><div id="figure"><img id="large" alt=""><svg id="boxes"></svg></div><div id="details"></div></div></div>
<script id="data" type="application/json">__DATA__</script>
<script>
const DATA = JSON.parse(document.getElementById("data").textContent);
const NAMES = Object.assign({}, DATA.actions, DATA.explanations);
const grid = document.getElementById("grid"), labelSel = document.getElementById("label"), outcomeSel = document.getElementById("outcome");
function outcome(r) {
  if (!r.true_actions) return "unlabelled";
  const p = [...r.predicted_actions].sort().join(), t = [...r.true_actions].sort().join();
  return p === t ? "right" : "wrong";
}
for (const key of Object.keys(NAMES)) {
  const o = document.createElement("option"); o.value = key; o.textContent = key + ": " + NAMES[key]; labelSel.appendChild(o);
}
DATA.records.forEach((r, i) => {
  const card = document.createElement("div");
  card.className = "card"; card.dataset.index = i; card.dataset.outcome = outcome(r);
  card.dataset.labels = [...r.predicted_actions, ...r.predicted_explanations, ...(r.true_actions || []), ...(r.true_explanations || [])].join(" ");
  const img = r.image ? `<img loading="lazy" src="${r.image}" alt="${r.file_name}">` : "";
  card.innerHTML = `${img}<div class="body"><span class="badge ${card.dataset.outcome}">${card.dataset.outcome}</span>` +
    `<b>${r.file_name}</b><br>${r.predicted_actions.map(k => NAMES[k]).join(", ") || "no action"}<br>` +
    `<small>${r.predicted_explanations.map(k => NAMES[k]).join("; ")}</small></div>`;
  card.addEventListener("click", () => open_(i));
  grid.appendChild(card);
});
function apply() {
  const label = labelSel.value, want = outcomeSel.value;
  let shown = 0;
  for (const card of grid.children) {
    const ok = (!label || card.dataset.labels.split(" ").includes(label)) && (!want || card.dataset.outcome === want);
    card.hidden = !ok; shown += ok;
  }
  document.getElementById("count").textContent = `${shown} of ${DATA.records.length} frames shown`;
  const hash = new URLSearchParams(); if (label) hash.set("label", label); if (want) hash.set("outcome", want);
  history.replaceState(null, "", hash.toString() ? "#" + hash : location.pathname);
}
function tops(r) {
  const out = [];
  for (const [key, ranked] of Object.entries(r.evidence || {})) {
    if (ranked.length && ranked[0].weight > 0) out.push([key, ranked[0]]);
  }
  return out;
}
function open_(i) {
  const r = DATA.records[i], [h, w] = r.image_size;
  document.getElementById("large").src = r.image || "";
  const svg = document.getElementById("boxes");
  svg.setAttribute("viewBox", `0 0 ${w} ${h}`); svg.setAttribute("preserveAspectRatio", "none");
  let shapes = r.objects.filter(o => o.selected).map(o =>
    `<rect x="${o.box[0]}" y="${o.box[1]}" width="${o.box[2] - o.box[0]}" height="${o.box[3] - o.box[1]}" fill="none" stroke="#e53935" stroke-width="1" opacity="0.6"/>`);
  const ev = tops(r);
  ev.forEach(([key, e], n) => {
    const o = r.objects[e.object], c = DATA.colours[n % DATA.colours.length], pad = 1.5 * (n % 3);
    shapes.push(`<rect class="evidence" data-explanation="${key}" x="${o.box[0] - pad}" y="${o.box[1] - pad}" width="${o.box[2] - o.box[0] + 2 * pad}" height="${o.box[3] - o.box[1] + 2 * pad}" fill="none" stroke="${c}" stroke-width="2" stroke-dasharray="4 2"/>`);
    shapes.push(`<text x="${o.box[0]}" y="${o.box[3] + 9}" font-size="9" fill="${c}" font-weight="bold">${String.fromCharCode(97 + n)}</text>`);
  });
  if (r.cells && r.cell_grid) {  // the scene cell each predicted explanation leans on most, lightly filled
    const [gh, gw] = r.cell_grid;
    r.predicted_explanations.forEach((key, n) => {
      const top = (r.cells[key] || [])[0];
      if (!top || top.weight <= 0) return;
      const c = DATA.colours[n % DATA.colours.length], [row, col] = top.cell;
      shapes.push(`<rect class="cell" data-explanation="${key}" x="${col * w / gw}" y="${row * h / gh}" width="${w / gw}" height="${h / gh}" fill="${c}" fill-opacity="0.18" stroke="${c}" stroke-width="0.5"/>`);
    });
  }
  svg.innerHTML = shapes.join("");
  const truth = new Set(r.true_explanations || []), labelled = !!r.true_explanations;
  const cls = k => !labelled ? "" : (truth.has(k) ? "tp" : "fp");
  const lines = r.predicted_explanations.map(k => {
    const n = ev.findIndex(([key]) => key === k);
    const mark = n < 0 ? "" : `<span class="swatch" style="border-color:${DATA.colours[n % DATA.colours.length]}"></span>[${String.fromCharCode(97 + n)}] `;
    const obj = n < 0 ? "" : ` &larr; ${r.objects[ev[n][1].object].class} (logit &minus;${ev[n][1].weight.toFixed(2)} without it)`;
    // Beside a cut other than 0.5, three digits: the probability and its cut must not read the same.
    const cut = r.cuts && r.cuts[k] !== undefined;
    const p = cut ? `${r.explanations[k].toFixed(3)}, decided above ${r.cuts[k].toFixed(3)}` : r.explanations[k].toFixed(2);
    return `<li class="${cls(k)}">${mark}${NAMES[k]} (${p})${obj}</li>`;
  });
  const missed = labelled ? r.true_explanations.filter(k => !r.predicted_explanations.includes(k)).map(k => `<li class="fn">missed: ${NAMES[k]}</li>`) : [];
  document.getElementById("details").innerHTML = `<h3>${r.file_name}</h3><p>${r.text}</p>` +
    `<p><b>Actions</b>: ${Object.entries(r.actions).map(([k, p]) => `${NAMES[k]} ${p.toFixed(2)}`).join(", ")}` +
    (r.true_actions ? `<br><b>True</b>: ${r.true_actions.map(k => NAMES[k]).join(", ") || "none"}` : "") + `</p>` +
    `<b>Explanations</b> (dashed: the object each leans on most; shaded: its scene cell)<ul>${lines.join("") || "<li>none predicted</li>"}${missed.join("")}</ul>` +
    `<p><small>Click anywhere outside to close.</small></p>`;
  document.getElementById("view").classList.add("open");
}
document.getElementById("view").addEventListener("click", e => { if (e.target.id === "view") e.currentTarget.classList.remove("open"); });
labelSel.addEventListener("change", apply); outcomeSel.addEventListener("change", apply);
const given = new URLSearchParams(location.hash.slice(1));
if (given.get("label")) labelSel.value = given.get("label");
if (given.get("outcome")) outcomeSel.value = given.get("outcome");
apply();
if (given.get("open") !== null && DATA.records[+given.get("open")]) open_(+given.get("open"));
</script></body></html>
"""
