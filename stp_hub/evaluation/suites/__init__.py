"""Simulator suites: each module builds one suite's envs (and experts, where it has them).

A suite module imports its simulator package only when an env is made, so listing suites,
reading presets and loading demo files work without it.
"""
