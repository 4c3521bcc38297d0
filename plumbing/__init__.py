"""Shared plumbing of the stations, the relay and the tools: the edges of the core.

Zenoh sessions and endpoints (:mod:`plumbing.zenoh_io`), the paced real-time loop and
process set-up (:mod:`plumbing.realtime`), mutual TLS (:mod:`plumbing.security`), MCAP
recording and reading (:mod:`plumbing.recorder`, :mod:`plumbing.logread`), files
(:mod:`plumbing.files`) and the command-line conventions (:mod:`plumbing.cliargs`).
Nothing here computes control: that is :mod:`common`.
"""
