"""The product benchmarks: the scripts whose tables the documentation shows.

`python -m benchmarks` lists them; `python -m benchmarks NAME [args]` runs one (the same as
`python benchmarks/NAME.py [args]`). One-off investigations live in `lab/` beside this folder.
"""
