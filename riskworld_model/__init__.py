"""riskworld_model: torch datasets over risk caches, the RiskWorld network, training and
evaluation."""

__version__ = "0.1.0"
