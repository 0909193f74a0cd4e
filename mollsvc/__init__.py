"""mollsvc: online self-supervised learning of traversal cost from overhead imagery.

The domain layer: pure array algorithms (costs, features, the learner), the mission store,
the service layer composing them, and the command-line interface.
"""
