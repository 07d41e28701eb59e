"""The paper's published numbers (Section V, Tables II-VI), transcribed for side-by-side tables.

Success rates are fractions (Tables III-IV are printed in percent in the paper); extra time is
(mean, std) in seconds.  None: the paper gives no value ("-").
"""

from __future__ import annotations

TABLE2_SUCCESS = {
    "hrmr": [1, 1, 1, 0.97, 0.93],
    "ppo2": [1, 1, 1, 0.96, 0.91],
    "non-hierar": [1, 1, 0.98, 0.95, 0.90],
    "ta": [1, 1, 0.96, 0.94, 0.88],
    "lstm": [1, 1, 0.97, 0.92, 0.85],
    "orca": [1, 0.96, 0.94, 0.89, 0.83],
}
TABLE2_EXTRA = {
    "hrmr": [(1.15, 0.72), (1.64, 1.45), (2.88, 1.67), (3.76, 2.32), (5.46, 2.13)],
    "ppo2": [(1.12, 0.80), (1.84, 1.55), (3.12, 1.81), (3.95, 2.63), (5.79, 2.51)],
    "non-hierar": [(1.53, 0.79), (2.07, 1.75), (3.52, 2.46), (4.41, 2.72), (6.34, 3.06)],
    "ta": [(1.28, 0.87), (2.63, 1.81), (4.16, 3.15), (5.47, 2.91), (7.52, 3.22)],
    "lstm": [(1.34, 0.74), (2.52, 1.78), (4.43, 2.82), (5.61, 3.14), (8.05, 3.61)],
    "orca": [(1.52, 0.96), (2.77, 1.97), (4.55, 3.08), (6.24, 3.52), (8.49, 3.90)],
}
TABLE5_SUCCESS = {
    "hrmr": [1, 1, 0.99, 0.97, 0.95],
    "ppo2": [1, 1, 0.98, 0.95, 0.93],
    "non-hierar": [1, 1, 0.97, 0.94, 0.91],
    "ta": [1, 1, 0.97, 0.91, 0.87],
    "lstm": [1, 1, 0.96, 0.89, 0.85],
    "orca": [1, 0.98, 0.95, 0.88, 0.83],
}
TABLE5_EXTRA = {
    "hrmr": [(2.24, 1.15), (2.83, 1.88), (3.25, 2.32), (4.48, 2.67), (6.13, 2.96)],
    "ppo2": [(2.46, 1.25), (2.97, 1.70), (3.36, 2.36), (4.98, 2.89), (6.42, 3.14)],
    "non-hierar": [(2.85, 1.58), (3.37, 2.08), (4.45, 2.75), (5.42, 3.22), (7.18, 3.29)],
    "ta": [(3.15, 1.41), (3.92, 2.61), (4.96, 2.96), (6.13, 3.09), (8.46, 3.47)],
    "lstm": [(3.08, 1.52), (3.98, 2.75), (5.13, 3.16), (6.75, 3.44), (8.81, 3.68)],
    "orca": [(3.49, 1.73), (4.28, 2.61), (5.46, 3.52), (7.46, 3.78), (9.56, 4.14)],
}
# Table III: policy trained for 3 robots, tested on N-1 .. N+4 = 2..7 robots.
TABLE3_SUCCESS = {
    "hrmr": [0.99, 0.96, 0.92, 0.87, 0.83, 0.48],
    "non-hierar": [0.97, 0.95, 0.79, 0.61, 0.39, 0.22],
}
# Table IV: policy trained for 5 robots, tested on 1, 3, 4, 5, 6, 7, 8 robots.
TABLE4_SUCCESS = {
    "hrmr-r5": [0.89, 0.93, 0.94, 0.93, 0.90, 0.85, 0.82],
    "non-hierar-r5": [0.76, 0.80, 0.83, 0.85, 0.78, 0.62, 0.49],
}
# Table VI: 12/15/18/20 robots, 10 obstacles, 3.5 m arena, radii halved, 400 steps.
TABLE6_SUCCESS = {
    "hrmr-r5": [0.97, 0.96, 0.93, 0.91],
    "ppo2": [0.96, 0.93, 0.91, 0.88],
    "non-hierar": [0.92, 0.89, 0.85, 0.82],
    "ta": [None, None, None, None],
    "lstm": [0.82, 0.65, 0.56, 0.50],
    "orca": [0.71, 0.63, 0.53, 0.48],
}
TABLE6_EXTRA = {
    "hrmr-r5": [(5.86, 2.35), (7.26, 3.10), (9.23, 3.26), (11.09, 3.45)],
    "ppo2": [(6.04, 3.53), (7.86, 3.42), (9.95, 3.37), (12.18, 3.53)],
    "non-hierar": [(6.75, 2.88), (8.33, 3.57), (11.79, 3.74), (14.16, 3.82)],
    "ta": [None, None, None, None],
    "lstm": [(9.57, 2.84), (11.68, 3.93), (13.42, 3.89), (15.18, 3.97)],
    "orca": [(11.72, 3.42), (14.18, 4.36), (16.58, 4.91), (18.24, 4.28)],
}

# The paper has one HRMR-Navi row in Table VI; our scalability policies are compared with it too.
for _key in ("hrmr-scal-v10", "hrmr-scal-v9", "hrmr-scal-v8", "hrmr-scal-v8-filter",
             "hrmr-scal-v7", "hrmr-scal-v6", "hrmr-scal-v5", "hrmr-scal-v4", "hrmr-scal-v3",
             "hrmr-scal-v2", "hrmr-scal"):
    TABLE6_SUCCESS[_key] = TABLE6_SUCCESS["hrmr-r5"]
    TABLE6_EXTRA[_key] = TABLE6_EXTRA["hrmr-r5"]

# hrmr-navi-r5-v2 and hrmr-navi-v3 to v8 (issue 10) are compared with the paper's
# HRMR-Navi row of each table they are in: the 3-robot policy's in Tables II and V, the
# 5-robot policy's in IV.
for _key in ("hrmr-v8", "hrmr-v7", "hrmr-v6", "hrmr-v5", "hrmr-v4", "hrmr-v3", "hrmr-v2"):
    for _table in (TABLE2_SUCCESS, TABLE2_EXTRA, TABLE5_SUCCESS, TABLE5_EXTRA):
        _table[_key] = _table["hrmr"]
    TABLE4_SUCCESS[_key] = TABLE4_SUCCESS["hrmr-r5"]
