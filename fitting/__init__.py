"""matacq's numeric core: models, solvers and metrics.

Pure functions and small estimator classes over numpy arrays. Nothing here does
I/O, talks HTTP or touches a database, so every model can be tested,
benchmarked and reused alone (see DESIGN.md, Layout).
"""
