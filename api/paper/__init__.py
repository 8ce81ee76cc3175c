"""The seed paper's simulation experiments (Liu, Luo, Qu 2024, section 5.1) and ``cellcal
reproduce``, which runs them and writes the report. Not calibration: the calibration is the core
(cellcal/); this package uses it as the paper's experiments do.

    draw.py         one simulated draw through the methods (pure numpy)
    experiments.py  Fig. 6, Table 1, Table 2 as plans of independent draws (pure numpy)
    settings.py     ReproduceSettings: how many draws (FULL, QUICK)
    pool.py         the worker processes that run the draws
    report.py       report.md from the results
    plots.py        the PNG figures
    run.py          run(): all of the above into an output directory
"""
