"""Exact finite-CMDP testbed for CARL: Theorem 1 (Eq. 2 vs Eq. 3) and the §5.1 oscillation.

Modules: cmdp (container, generator, hypothesis strategies), evaluation (exact evaluation,
Q-functions, policy iteration, enumeration), theorem (problems 2 and 3, both directions of
Theorem 1, CLI), oscillation (evaluate-relabel-solve iteration, cycle detection, CLI), search
(hypothesis searches for minimal counterexamples, CLI), cli (shared command-line plumbing).
See tabular/README.md for the results.
"""
import os

# The batched solves are on stacks of <= 6x6 matrices: OpenBLAS worker threads only add overhead
# (they busy-wait on a shared machine). This touches numpy's OpenBLAS only (not torch's OpenMP/MKL)
# and only if numpy is not imported yet; an explicit OPENBLAS_NUM_THREADS wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
