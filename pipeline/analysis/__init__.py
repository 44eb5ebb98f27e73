"""Tables, statistics and plots made from evaluations: the paper-layout tables (tables.py),
the grasp tables (grasp_tables.py), the demo report (demo_report.py)."""
