-- Every log of the registry with its state and reason, for `changedet logs list` (changedet.evidence.registry).
-- $status: only logs in this state (NULL: all).
SELECT log_id, region, status, reason, frames, ingested_at AS registered_at, fingerprint
FROM logs
WHERE $status IS NULL OR status = $status
ORDER BY log_id;
