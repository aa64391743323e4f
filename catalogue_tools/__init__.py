"""Crater catalogues: Robbins ingestion, the synthetic default world, rim-height correction, visibility index."""
