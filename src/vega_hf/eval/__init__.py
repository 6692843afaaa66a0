"""Evaluation: PDM score (PDMS / EPDMS), instruction-following and open-loop metrics."""
