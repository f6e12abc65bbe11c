"""The HTTP API under ``/api/v1``: dependencies, error shape, one router module per resource."""
