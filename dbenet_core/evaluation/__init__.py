"""Evaluation: the benchmark runners (:mod:`.benchmarks`: 3DMatch / 3DLoMatch, KITTI pairs, a pair
list), their metrics (:mod:`.metrics`: FMR, IR, RR, RTE / RRE, ATE / RPE), the real-data yardstick
(:mod:`.yardstick`) and its command line, ``dbenet eval real`` (:mod:`.cli`)."""
