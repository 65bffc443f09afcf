"""Evaluation: the protocol on fixed test/validation routes (`protocol`), learning curves (`curves`) and
the prompt workbench (`workbench`); the metrics themselves live in `vlmrl.metrics`."""
