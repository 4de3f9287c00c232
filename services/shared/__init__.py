"""Libraries two or more deployables use (services, the ground station): one definition each.

Below the services, above services.common: a shared module imports only services.common,
services.shared and third-party packages, never a service package (tests/test_layers.py).
"""
