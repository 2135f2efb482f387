"""Applications over the envs and the policies: the demo (``activepose-demo``) and the rerun
inspector (``activepose-inspect``).

``activepose_envs`` (the envs and what they are built from) and ``policies`` (agents, assessors,
trackers) never import this package; it imports both.
"""
