"""Pipeline stages shared by the recipes (training, banks, alignment, closed loop, latency, report)."""
