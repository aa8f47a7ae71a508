"""Experiments that train and evaluate many runs: the paper-tables benchmark (``benchmarks/paper_tables.py``):
:mod:`.plan` (rows, trainings, cells), :mod:`.runs` (one resumable run), :mod:`.runner` (the loop),
:mod:`.report` (JSON and Markdown), :mod:`.claims` (the paper's claims judged over seeds),
:mod:`.paper_numbers` (the paper's own numbers), :mod:`.executor` (how train.py / eval.py are called)."""
