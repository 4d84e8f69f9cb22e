"""`python -m cocol_dist ...` is `cocol-dist ...`."""
from .cli import main

main(prog_name="cocol-dist")
