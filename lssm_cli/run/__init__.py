"""Orchestration: drivers that wire environments, models and policies into runs (the way
dreamerv3's ``embodied/run`` stands apart from the agent).

``collect`` runs a policy in an env and commits episodes (the worker pool), ``loop`` the
learn-to-control loop of Algorithm 1, ``policy_eval`` and ``fly_to_marker`` the policy
evaluation protocols (thesis Table 3.6 and section 3.5.2), ``relabel`` goal relabellers
built from an env's reward. The library packages below never import this one.
"""
