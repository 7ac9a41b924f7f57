-- 008_element_changes: the changelog view element_changes (sql/views/07_element_changes.sql) and the named query
-- changelog (sql/queries/changelog.sql), read by `changedet changelog`. Views are created after the migrations on
-- every writable open (sql.install_views); this migration makes a store that predates the view take one writable
-- open before read-only readers use it (MapStore.open refuses an older schema read-only). Nothing else changes.
DROP VIEW IF EXISTS element_changes;
