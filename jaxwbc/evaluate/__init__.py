"""Paired evaluation of controllers over operator draws.

run.py        the evaluation: draws, controllers, pairs.csv, report.json / .md
bootstrap.py  paired bootstrap confidence intervals of a ratio of means
plots.py      its figures
command.py    `jaxwbc evaluate`
"""
