"""Evaluation: routers, test cases, scoring, the report."""
