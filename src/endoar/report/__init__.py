"""Self-contained HTML reports with PNG figures (matplotlib, Agg backend)."""
