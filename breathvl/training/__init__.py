"""Training the project's own perception models (depth, landmarks) on generated cases.

Only :mod:`breathvl.training.nets`, :mod:`~breathvl.training.train` and
:mod:`~breathvl.training.export` import torch, which is the optional ``train`` extra
(``pip install -e .[train]``), never a runtime dependency; the case plan and the
dataset are numpy only.
"""
