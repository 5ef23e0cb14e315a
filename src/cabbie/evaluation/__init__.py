"""Evaluation: test cases, the harness, scoring, the report (the routers: ``routing``)."""
