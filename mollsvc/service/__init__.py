"""The service layer: framework-free functions composing the store and the algorithms.

Used by the CLI, the HTTP API and the workers alike.
"""
