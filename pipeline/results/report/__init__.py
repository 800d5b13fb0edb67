"""`pipeline report`: the paper's tables, plots and a browsable page, from the results tables.

Written to `<workspace>/results/report/` (replaced as a whole on every call; it is derived from
the results tables and the evaluated dataset's shards, which are the record):

    index.html            the page: runs and their protocol, both tables, plots, a frame
                          browser and a segment view; open it with a double click
    report.md             the same in Markdown (frames with their concepts, no segment view)
    table1.{md,csv,tex}   DCG vs DRIVE: conditions down, models across, a-MAE (deg), d-MAE (m),
                          the multitask run's angle and distance MAE, and V_k, with a legend
    table2.{md,csv,tex}   at P1 sigma 0.08: row A (L_init only = the DCG, as in the paper), a
                          labelled control (DRIVE's epochs, no losses), A+Ci+Si, A+Co+So, all
    plots/<metric>.{png,svg}     each metric against the perturbation levels, one line per run
    frames/frameNNN.jpg   the frame browser's sampled frames, as the dataset stores them
    segments/segmentN.{png,svg}  true and predicted angle and distance, and V_k, over time
    report.json           the runs, split, k, clip_untrained, frames and segments shown

Both the page and report.md carry a "Protocol" section: per run the telemetry input, the
concept scale of Ci/Si, the training and evaluation attacks (space, step, norm, eps), P3's scope
and the training attack's objective at its start point and after its last step.

Modules: data (what is read), protocol (each run's recorded protocol), tables (Table 1 and 2
as data), render (Markdown, CSV, LaTeX), plots, frames (the browser's cards), segments, page
(the HTML) and build (writes it all).
"""

from pipeline.results.report.build import DEFAULT_FRAMES, Report, build_report
from pipeline.results.report.data import CONTROL_ROW, ROW_A, ablation_label, run_label

__all__ = [
    "CONTROL_ROW",
    "DEFAULT_FRAMES",
    "ROW_A",
    "Report",
    "ablation_label",
    "build_report",
    "run_label",
]
