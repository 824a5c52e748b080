"""Interchange: recordings to MCAP (Foxglove) and Parquet (`vertip export FILE --mcap OUT --parquet OUT`)."""

from .mcap_out import export_mcap
from .parquet_out import export_parquet

__all__ = ["export_mcap", "export_parquet"]
