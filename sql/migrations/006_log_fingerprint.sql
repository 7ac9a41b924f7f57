-- 006_log_fingerprint: what a quarantined log's files looked like when it was judged (changedet.evidence.registry
-- .log_fingerprint: sha256 over each file's relative path, size and mtime), so the next nightly run retries a
-- quarantined log whose files changed since (a folder still being copied, a truncated file replaced).
-- Rows written before this migration hold NULL: no record of what was seen, so they are retried only by hand
-- (`changedet logs retry`).
ALTER TABLE logs ADD COLUMN fingerprint VARCHAR;
