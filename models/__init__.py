"""The science layer: synthetic cohorts, patient models, controllers, simulators and metrics.

Imports only the standard library, numpy, scipy, torch and (for reports) matplotlib; never the web layer.
"""

__all__: list[str] = []
