"""Stored runs and corpora: recording a source into series.csv, embeddings.f32 and run.json (`recording`), those
files' formats and their one record (`seriescsv`, `embeddingfile`, `runrecord`), rescoring new sentences on stored
embeddings, corpora encoded by local workers or Ray (`corpus`, `encodejob`, `raycluster`), and the paper's
experiment (`experiment`); a recogniser's own series on a stored run, a weighted ensemble's included, and
calibrate on it (`weightedruns`).

May import: `view`, `method`, `towers`, `frames`, `base`. Ray only in `raycluster`.
"""
