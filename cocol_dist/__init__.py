"""cocol_dist: communication-efficient decentralized learning for robot teams.

    import cocol_dist as cd
    cd.init()
    opt = cd.DecentralizedOptimizer(model.parameters(), algorithm="cocol",
                                    topology=cd.topology.ring(cd.world_size()), lr=5e-3)
"""
from . import topology
from .algorithms import ALGORITHMS
from .network import ByteCounter, CommunicationError, MessageMismatch, NeighborTimeout, ProcessGroupNetwork
from .optimizer import DecentralizedOptimizer
from .runtime import init, is_initialized, rank, shutdown, world_size
from .simnet import SimNetwork
from .team import StackedModel
from .topology import TopologyError

__version__ = "0.1.0"

__all__ = ["init", "rank", "world_size", "shutdown", "is_initialized", "DecentralizedOptimizer", "topology",
           "ALGORITHMS", "ByteCounter", "ProcessGroupNetwork", "CommunicationError", "NeighborTimeout",
           "MessageMismatch", "TopologyError", "SimNetwork", "StackedModel", "__version__"]
