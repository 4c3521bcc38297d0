"""The command-line tools around the core: simulate, compare, sweep, replay, plot, demo.

Each ``main(argv) -> int`` parses its flags, reads files at the edge (:mod:`plumbing`)
and calls the core (:mod:`common`).
"""
