"""Pure numerical stages of relume: arrays in, arrays out, no I/O.

Nothing in this package imports from :mod:`pipeline`.
"""
