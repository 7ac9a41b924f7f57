-- Every log the registry knows, ingested or quarantined (changedet.night.discover_logs skips them, except a
-- quarantined log whose files changed since its fingerprint was taken).
SELECT log_id, status, region, reason, fingerprint FROM logs ORDER BY log_id;
