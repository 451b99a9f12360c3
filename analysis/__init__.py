"""Log analysis: step-response metrics, time-optimal bounds, reports (pure cores)."""
