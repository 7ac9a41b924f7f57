-- The base tables of a store and their columns (mapstore.integrity.check_store compares them with the schema the
-- migrations up to the store's version make). Views are left out: every writable open re-creates them.
SELECT c.table_name, c.column_name, c.data_type
FROM duckdb_columns() AS c
JOIN duckdb_tables() AS t
  ON t.database_name = c.database_name AND t.schema_name = c.schema_name AND t.table_name = c.table_name
WHERE c.database_name = current_database() AND c.schema_name = 'main' AND NOT t.internal
ORDER BY c.table_name, c.column_index;
