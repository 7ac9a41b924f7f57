-- Register a drive log that is bad for good (changedet.logs.LogError) as quarantined with its reason and the
-- fingerprint of its files when it was judged (changedet.night.quarantine_log), so later nightly runs skip it
-- until its files change and a person can look at it (`changedet logs list`). A log already in the registry
-- keeps its row.
INSERT INTO logs (log_id, region, status, reason, frames, fingerprint)
VALUES ($log_id, $region, 'quarantined', $reason, $frames, $fingerprint)
ON CONFLICT (log_id) DO NOTHING;
