"""One module per algorithm; `ALGORITHMS` maps the public names to their classes."""
from .allreduce import AllReduce
from .base import Algorithm, Hyperparameter
from .cocol import CoCoL
from .dinno import DiNNO
from .dsgd import DSGD
from .dsgt import DSGT
from .kgt import KGT

ALGORITHMS = {cls.name: cls for cls in (CoCoL, DiNNO, DSGT, KGT, DSGD, AllReduce)}

__all__ = ["ALGORITHMS", "Algorithm", "Hyperparameter", "CoCoL", "DiNNO", "DSGT", "KGT", "DSGD", "AllReduce"]
