"""A small standard-library client for the rlattack HTTP service.

    from rlattack_client import Client
    c = Client("http://127.0.0.1:8080")
    out = c.attack([[0.0] * 60], attack="dapgd", policy="paper-shape-untrained", epsilon=0.1, iterations=100)
    out["adversarial_observations"], out["diagnostics"]["mean"]["bhattacharyya"]

Every non-2xx answer raises :class:`ApiError` carrying the service's JSON error body
(``error``, ``error_type``, ``field``), the HTTP status and, for 429, ``retry_after``.
"""

from .client import ApiError, Client

__all__ = ["ApiError", "Client"]
__version__ = "0.1.0"
