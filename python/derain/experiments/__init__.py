"""Experiments that regenerate the paper's tables and figures into ``reports/``.

``batching`` (Table 1, Figures 8-9: the three batching schemes over several seeds), ``steering``
(Table 2, Figures 10-16: PilotNet on clear, rainy and derained test frames, and the inference speed
table), ``report`` (``reports/README.md`` from their results). Every number and figure in
``reports/`` is written by these commands from measured results, never by hand.

Importing this package is cheap (no torch, no matplotlib); the work is imported by the commands.
"""
