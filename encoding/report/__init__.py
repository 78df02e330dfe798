"""The tables: the ROI table (the seed's Table 9.1), the variance partition and the joint model per ROI,
the comparison with the seed's published numbers, and ``p2v report``'s files.
"""
from __future__ import annotations

from .joint_summary import joint_summary, JointSummary
from .partition_table import partition_table, PartitionTable
from .published import SEED_DIGIT_ERRORS, SEED_TABLE_9_1, PublishedRow
from .roi_table import roi_table, ROITable
from .seed_comparison import seed_comparison
from .write import write_report

__all__ = [
    "joint_summary",
    "JointSummary",
    "partition_table",
    "PartitionTable",
    "PublishedRow",
    "SEED_DIGIT_ERRORS",
    "SEED_TABLE_9_1",
    "roi_table",
    "ROITable",
    "seed_comparison",
    "write_report",
]
