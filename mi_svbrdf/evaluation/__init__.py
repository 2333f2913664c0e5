"""Evaluation against ground truth: one metric vocabulary.

- :mod:`.metrics`: map RMSE, normal angle, light error, the SVBRDF metric set;
- :mod:`.table1`: the synthetic benchmark (the paper's Table 1, Fig. 6, Fig. 8) and the Init rows.
"""
