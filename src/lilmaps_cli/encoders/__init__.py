"""Text encoders (label and query embeddings) and per-pixel input variants."""
