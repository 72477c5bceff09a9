"""Monitoring pipeline: a recording (twin or field log) through `monitor.STAGES` over a typed `state.RunState`.

reading -> registration -> ground (estimation) -> scoring (only with a truth file) -> plots, report, metrics.
"""
