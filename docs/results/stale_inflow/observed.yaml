adapt_retrieval_recent_fraction: 1.0
adapt_stale_inflow: observed
