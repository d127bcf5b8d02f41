"""What the fork server imports once for every child of a swarm (deploy/forkserver.py).

Everything an agent, the world or the learner imports at start-up (not torch._dynamo: the learner's
optimizer is learner/adam.py's, which needs none); importing here is all it does: no Zenoh session, no
torch parallel region, no thread, so forking after it is safe.
"""
import torch  # noqa: F401

import agents.data  # noqa: F401
import agents.node  # noqa: F401
import deploy.cli  # noqa: F401
import learner.server  # noqa: F401
import learner.world_node  # noqa: F401

import gc  # noqa: E402

# Every object imported so far moves to the permanent generation: a child's collections then never
# walk (and so never write, i.e. copy) the pages the server's objects live on.
gc.collect()
gc.freeze()
