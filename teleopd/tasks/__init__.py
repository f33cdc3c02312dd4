"""
Fixed-rate tasks: one module per rate, wiring only (read -> step -> write) over explicit ports.
"""
