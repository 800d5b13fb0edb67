"""`pipeline report`: the paper's tables, plots and a browsable page, from the results tables.

Written to `<workspace>/results/report/` (replaced as a whole on every call; it is derived from
the results tables and the evaluated dataset's shards, which are the record):

    index.html            the page: runs and their protocol, both tables, plots, a frame
                          browser and a segment view; open it with a double click
    report.md             the same in Markdown (frames with their concepts, no segment view)
    table1.{md,csv,tex}   DCG vs DRIVE: conditions down, models across, a-MAE (deg), d-MAE (m),
                          the multitask run's angle and distance MAE, and V_k, with a legend
    table2.{md,csv,tex}   the DRIVE ablations A, A+Ci+Si, A+Co+So, all at P1 sigma 0.08
    plots/<metric>.{png,svg}     each metric against the perturbation levels, one line per run
    frames/frameNNN.jpg   the frame browser's sampled frames, as the dataset stores them
    segments/segmentN.{png,svg}  true and predicted angle and distance, and V_k, over time
    report.json           the runs, split, k, clip_untrained, frames and segments shown

Modules: data (what is read), tables (Table 1 and 2 as data), render (Markdown, CSV, LaTeX),
plots, frames (the browser's cards), segments, page (the HTML) and build (writes it all).
"""

from pipeline.results.report.build import DEFAULT_FRAMES, Report, build_report
from pipeline.results.report.data import ablation_label, run_label

__all__ = ["DEFAULT_FRAMES", "Report", "ablation_label", "build_report", "run_label"]
