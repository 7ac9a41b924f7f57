-- Release quarantined logs (`changedet logs retry`, or the nightly run for a log whose files changed): their
-- registry rows go, so the next discovery finds the folders new and processes them again. Ingested logs are
-- never released (their evidence is in the store). Returns the released ids.
DELETE FROM logs
WHERE status = 'quarantined' AND log_id IN (SELECT unnest($ids::VARCHAR[]))
RETURNING log_id;
