"""Figures and tables for results pages: training curves, trajectories, joint errors, success rates, data efficiency.

Every figure is one function that takes plain data (metrics records, arrays, rate dicts as ``jaxact.sim.evaluate``
reports them), refuses bad input with ``ReportError`` naming what is wrong, and writes a PNG (matplotlib, Agg).
"""

from jaxact.report.plots import (
    ReportError,
    act_loss_figure,
    bc_curves_figure,
    data_efficiency_figure,
    joint_error_figure,
    success_figure,
    trajectory_figure,
)
from jaxact.report.tables import rate_cell, rate_table_markdown, replace_section

__all__ = ["ReportError", "act_loss_figure", "bc_curves_figure", "trajectory_figure", "joint_error_figure",
           "success_figure", "data_efficiency_figure", "rate_cell", "rate_table_markdown", "replace_section"]
