"""The paper's method over time, on plain arrays: the series maths (SMA, LA slope, threshold, first crossing) and
the recognisers that run it sample by sample (`Recognizer`, `Watcher`), and weighted
prompt ensembles (`ensemble`).

May import: `towers`, `frames`, `base`.
"""
