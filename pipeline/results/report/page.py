"""`results/report/index.html`: one self-contained page (inline styles and script, images as
files beside it, no network fetch), opened with a double click.

Sections: the untrained-CLIP warning (when any run used one), the runs and their recorded
hyperparameters, Table 1 and Table 2 with their legends, the protocol (per run: telemetry,
concept scale, attacks, P3 scope, attack objective), the plots, the frame browser and the segment
view. A little plain JavaScript sorts the tables and filters the frame cards; it marks
`<body data-ready="1">` once it has run, which the browser test reads.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from html import escape

from pipeline.results.report.frames import HELD, LEFT, NEW, TASKS, FrameCard
from pipeline.results.report.render import cell_text
from pipeline.results.report.segments import SegmentPlot
from pipeline.results.report.tables import Table

UNITS = {"angle": "deg", "distance": "m"}
RUN_FIELDS = (
    ("run", "run_id"),
    ("stage", "stage"),
    ("task", "task"),
    ("losses", "losses"),
    ("preset", "preset"),
    ("CLIP", "clip"),
    ("seed", "seed"),
    ("epochs", "epochs"),
    ("best epoch", "best_epoch"),
    ("dataset", "dataset"),
    ("concepts", "concepts"),
    ("teacher", "parent_run"),
)
STYLE = """
body{font:14px/1.45 system-ui,sans-serif;margin:0 auto;max-width:1400px;padding:0 16px 40px;
color:#1b1f24;background:#fff}
h1{font-size:22px;margin:18px 0 4px}h2{font-size:18px;margin:28px 0 8px;border-bottom:1px solid
#d0d7de;padding-bottom:4px}nav a{margin-right:14px}.meta{color:#57606a}
.warning{background:#fff1c2;border:2px solid #d4a72c;padding:10px 14px;margin:12px 0;
font-weight:600}table{border-collapse:collapse;margin:6px 0}th,td{border:1px solid #d0d7de;
padding:3px 8px;text-align:right;white-space:nowrap}th{background:#f6f8fa}td:first-child,
th:first-child{text-align:left}table.sortable th{cursor:pointer}ul.legend{font-size:12px;
color:#424a53;max-width:1100px}.plots img{max-width:100%;border:1px solid #eee;margin:4px 0}
.wide{overflow-x:auto}details pre{font-size:11px;max-width:900px;white-space:pre-wrap}
.controls{margin:8px 0;display:flex;gap:16px;align-items:center}
.cards{display:grid;grid-template-columns:1fr;gap:12px}
.card{border:1px solid #d0d7de;border-radius:6px;padding:8px;display:flex;gap:12px}
.card img,.noimage{width:224px;height:224px;flex:none}.noimage{background:#eee;display:flex;
align-items:center;justify-content:center;text-align:center;font-size:12px;color:#555}
.frame{flex:none;width:224px;font-size:12px;overflow-wrap:anywhere}
.models{flex:1;min-width:0;display:grid;grid-template-columns:repeat(auto-fit,minmax(380px,1fr));
gap:12px;font-size:12px}.models h4{margin:0 0 4px}.card table{font-size:12px}
.concepts{display:grid;grid-template-columns:repeat(3,1fr);gap:6px}.concepts ol{margin:2px 0;
padding-left:18px}.concepts li{overflow-wrap:anywhere}li.left{list-style:none;color:#8c959f}
mark{background:#ffd8b5}.hidden{display:none}th[colspan]{text-align:center}
.concepts div+div li.held{color:#6e7781}
"""
SCRIPT = """
(function(){
  function key(cell){var t=cell.textContent.trim();var n=parseFloat(t);
    return isNaN(n)?t.toLowerCase():n;}
  document.querySelectorAll('table.sortable').forEach(function(table){
    var heads=table.querySelectorAll('thead tr:last-child th');
    heads.forEach(function(th,col){th.addEventListener('click',function(){
      var body=table.tBodies[0];var rows=Array.prototype.slice.call(body.rows);
      var up=th.dataset.order!=='asc';th.dataset.order=up?'asc':'desc';
      rows.sort(function(a,b){var x=key(a.cells[col]),y=key(b.cells[col]);
        return (x<y?-1:x>y?1:0)*(up?1:-1);});
      rows.forEach(function(r){body.appendChild(r);});});});});
  var text=document.getElementById('filter'),changed=document.getElementById('changed');
  var count=document.getElementById('shown');
  function apply(){var q=text.value.toLowerCase(),n=0;
    document.querySelectorAll('.card').forEach(function(card){
      var ok=card.textContent.toLowerCase().indexOf(q)>=0&&
        (!changed.checked||card.dataset.changed==='1');
      card.classList.toggle('hidden',!ok);if(ok){n++;}});
    count.textContent=String(n);}
  if(text){text.addEventListener('input',apply);changed.addEventListener('change',apply);apply();}
  document.body.dataset.ready='1';
})();
"""


@dataclass
class PageInputs:
    """Everything the page shows, already computed (paths relative to the page)."""

    title: str
    meta: str
    runs: list[dict]
    untrained_note: str | None
    tables: list[tuple[Table, dict[str, str]]]
    protocol: list[str]
    plots: list[tuple[str, str]]
    cards: list[FrameCard]
    conditions: list[str]
    k: int
    segments: list[SegmentPlot] = field(default_factory=list)
    frames_note: str = ""


def _cell(value) -> str:
    return "–" if value is None or value == "" else escape(str(value))


def runs_section(runs: list[dict]) -> str:
    """The runs with what each recorded: ids, stage, preset, CLIP and its protocol choices."""
    head = "".join(f"<th>{escape(name)}</th>" for name, _ in RUN_FIELDS)
    rows = []
    for run in runs:
        cells = "".join(f"<td>{_cell(run.get(field))}</td>" for _, field in RUN_FIELDS[:6])
        clip = "untrained (no pretrained weights)" if run.get("clip_untrained") else "pretrained"
        cells = cells[: -len("</td>")] + f" ({clip})</td>"
        cells += "".join(f"<td>{_cell(run.get(field))}</td>" for _, field in RUN_FIELDS[6:])
        rows.append(f"<tr>{cells}</tr>")
    protocol = "".join(
        f"<details><summary>hyperparameters of {escape(r['run_id'])}</summary><pre>"
        f"{escape(json.dumps(json.loads(r['hyperparameters'] or '{}'), indent=2, sort_keys=True))}"
        "</pre></details>"
        for r in runs
    )
    return (
        f'<h2 id="runs">Runs</h2><div class="wide"><table class="sortable"><thead><tr>{head}'
        f"</tr></thead><tbody>{''.join(rows)}</tbody></table></div>{protocol}"
    )


def protocol_section(lines: list[str]) -> str:
    """The protocol each run's figures depend on, one list item per run."""
    items = "".join(f"<li>{escape(line)}</li>" for line in lines)
    return f'<h2 id="protocol">Protocol</h2><ul class="protocol">{items}</ul>'


def table_html(table: Table, links: dict[str, str]) -> str:
    """A table with a group header row, unit-labelled columns, its legend and file copies."""
    several = len(table.groups) > 1
    top = ""
    if several:
        span = len(table.metrics)
        groups = "".join(f'<th colspan="{span}">{escape(g)}</th>' for g in table.groups)
        top = f"<tr><th></th>{groups}</tr>"
    names = "".join(f"<th>{escape(table.header(m))}</th>" for _, m in table.columns())
    body = []
    for r, label in enumerate(table.rows):
        cells = "".join(
            f"<td>{escape(cell_text(table.cells[r][table.groups.index(g)][m]))}</td>"
            for g, m in table.columns()
        )
        body.append(f"<tr><td>{escape(label)}</td>{cells}</tr>")
    legend = "".join(f"<li>{escape(text)}</li>" for text in table.legend)
    copies = " · ".join(f'<a href="{escape(href)}">{escape(n)}</a>' for n, href in links.items())
    anchor = "table1" if table.title.startswith("Table 1") else "table2"
    return (
        f'<h2 id="{anchor}">{escape(table.title)}</h2>'
        f'<table class="sortable"><thead>{top}<tr><th>{escape(table.stub)}</th>{names}</tr>'
        f"</thead><tbody>{''.join(body)}</tbody></table>"
        f'<ul class="legend">{legend}</ul><p class="meta">copies: {copies}</p>'
    )


def _number(value: float | None, unit: str = "") -> str:
    return "–" if value is None else f"{value:.2f}{unit}"


def _concept_list(label: str, concepts) -> str:
    """One condition's concepts: held plain, new marked, left struck through."""
    items = []
    for c in concepts:
        text = escape(c.statement)
        if c.state == LEFT:
            items.append(f'<li class="left" title="left the top-k"><s>{text}</s></li>')
        elif c.state == NEW:
            items.append(f'<li class="new" title="new in the top-k"><mark>{text}</mark></li>')
        else:
            items.append(f'<li class="{HELD}">{text}</li>')
    listed = f"<ol>{''.join(items)}</ol>" if items else "<p>– (not evaluated)</p>"
    return f"<div><b>{escape(label)}</b>{listed}</div>"


def _model_html(model, truth: dict, conditions: list[str], k: int) -> str:
    """One model's block of a card: truth and predictions per condition, V_k, the concepts."""
    head = "".join(f"<th>{escape(c)}</th>" for c in conditions)
    rows = [
        f"<tr><td>{t} ({UNITS[t]})</td><td>{_number(truth[t])}</td>"
        + "".join(f"<td>{_number(model.predicted[c][t])}</td>" for c in conditions)
        + "</tr>"
        for t in TASKS
    ]
    vk = "".join(f"<td>{_number(model.overlap[c])}</td>" for c in conditions)
    rows.append(f"<tr><td>V_{k}</td><td></td>{vk}</tr>")
    lists = "".join(_concept_list(c, model.concepts[c]) for c in conditions)
    return (
        f"<div><h4>{escape(model.model)} <span class=meta>{escape(model.run_id[:8])}</span></h4>"
        f"<table><thead><tr><th></th><th>truth</th>{head}</tr></thead><tbody>{''.join(rows)}"
        f'</tbody></table><div class="concepts">{lists}</div></div>'
    )


def card_html(card: FrameCard, conditions: list[str], k: int) -> str:
    """One frame: the image, then per model side by side its predictions, V_k and concepts."""
    if card.image:
        image = f'<img src="{escape(card.image)}" width="224" height="224" alt="frame">'
    else:
        image = f'<div class="noimage">{escape(card.image_note)}</div>'
    changed = any(c.state != HELD for m in card.models for cs in m.concepts.values() for c in cs)
    models = "".join(_model_html(m, card.truth, conditions, k) for m in card.models)
    return (
        f'<div class="card" data-changed="{"1" if changed else "0"}"><div class="frame">{image}'
        f"<br><b>{escape(card.segment_id)}</b><br>frame {card.frame_index}</div>"
        f'<div class="models">{models}</div></div>'
    )


def browser_section(inputs: PageInputs) -> str:
    """The frame cards with a text filter and a 'concepts changed' switch."""
    k = inputs.k
    note = f'<p class="warning">{escape(inputs.frames_note)}</p>' if inputs.frames_note else ""
    cards = "".join(card_html(c, inputs.conditions, k) for c in inputs.cards)
    return (
        f'<h2 id="frames">Frame browser</h2>{note}<p class="meta">A seeded sample of '
        f"{len(inputs.cards)} frames. Per model: predictions per condition, the frame's V_{k} "
        f"and its top-{k} concepts; <mark>marked</mark> concepts are new in the top-{k}, "
        f"<s>struck-through</s> ones left it.</p>"
        '<div class="controls"><label>filter <input id="filter" type="search" '
        'placeholder="concept, segment..."></label><label><input id="changed" type="checkbox">'
        ' only frames whose concepts changed</label><span><span id="shown">'
        f'{len(inputs.cards)}</span> shown</span></div><div class="cards">{cards}</div>'
    )


def segments_section(segments: list[SegmentPlot]) -> str:
    """One figure per sampled segment, each linking its SVG."""
    figures = "".join(
        f'<figure><img src="{escape(s.png.parent.name)}/{escape(s.png.name)}" alt="segment">'
        f'<figcaption>{escape(s.segment_id)} (<a href="{escape(s.svg.parent.name)}/'
        f'{escape(s.svg.name)}">SVG</a>)</figcaption></figure>'
        for s in segments
    )
    return f'<h2 id="segments">Segment view</h2><div class="plots">{figures}</div>'


def render_page(inputs: PageInputs) -> str:
    """The whole page as one HTML string."""
    warning = (
        f'<p class="warning">{escape(inputs.untrained_note)}</p>' if inputs.untrained_note else ""
    )
    plots = "".join(
        f'<figure><img src="{escape(png)}" alt="plot"><figcaption><a href="{escape(svg)}">SVG'
        "</a></figcaption></figure>"
        for png, svg in inputs.plots
    )
    nav = "".join(
        f'<a href="#{a}">{n}</a>'
        for a, n in (
            ("runs", "runs"),
            ("table1", "Table 1"),
            ("table2", "Table 2"),
            ("protocol", "protocol"),
            ("plots", "plots"),
            ("frames", "frames"),
            ("segments", "segments"),
        )
    )
    sections = [
        runs_section(inputs.runs),
        *(table_html(t, links) for t, links in inputs.tables),
        protocol_section(inputs.protocol),
        f'<h2 id="plots">Plots</h2><div class="plots">{plots}</div>',
        browser_section(inputs),
        segments_section(inputs.segments),
    ]
    return (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        f"<title>{escape(inputs.title)}</title><style>{STYLE}</style></head><body>"
        f"{warning}<h1>{escape(inputs.title)}</h1><p class=meta>{escape(inputs.meta)}</p>"
        f"<nav>{nav}</nav>{''.join(sections)}<script>{SCRIPT}</script></body></html>\n"
    )
