"""Exact finite-CMDP testbed for CARL: Theorem 1 (Eq. 2 vs Eq. 3) and the §5.1 oscillation.

Modules: cmdp (container, numpy generator), evaluation (exact evaluation, Q-functions, policy
iteration, enumeration), relabel (R_max, the penalty and the Eq. 3 / Eq. 5 relabel), theorem
(problems 2 and 3, both directions of Theorem 1, CLI), oscillation (evaluate-relabel-solve
iteration, cycle detection, CLI), incremental (the small-step M = K = 1 iteration with step
sizes, its convergence certificate and limit-cycle detection, CLI), episode_cost (what Eq. 2's
point-wise bound allows an episode of T steps to cost, CLI), finite_horizon (exact evaluation with gamma = 1
over T steps), episodes (datasets sampled by a behaviour policy), offline_bound (the offline verdict's
estimator and interval, checked against exact costs, CLI), search (hypothesis searches
for minimal counterexamples, CLI), strategies (hypothesis strategies, for tests and search only),
cli (shared command-line plumbing). Only search and strategies import hypothesis. Names follow
carl.py: cost_limit (κ), cost_updates (M), policy_updates (K). See tabular/README.md for the results.
"""
import os

# The batched solves are on stacks of <= 6x6 matrices: OpenBLAS worker threads only add overhead
# (they busy-wait on a shared machine). This touches numpy's OpenBLAS only (not torch's OpenMP/MKL)
# and only if numpy is not imported yet; an explicit OPENBLAS_NUM_THREADS wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
