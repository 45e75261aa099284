"""Accuracy against the virtual light stage's ground truth (design §14).

:mod:`~srf.eval.protocol` (ground truth, the LDR scoring, material-class regions, records)
is shared by :mod:`~srf.eval.static` (``srf eval --suite static``: new views and lights of the
undeformed object) and :mod:`~srf.eval.deform` (``--suite deform``: warps and look-up
methods); :mod:`~srf.eval.impostor` measures the impostor (hull error, visibility agreement).
"""
