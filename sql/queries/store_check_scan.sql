-- Read every row and every column of one table (mapstore.integrity: {table} is a quoted identifier from
-- store_check_columns): DuckDB checks each block it reads, so a truncated or damaged file fails here.
SELECT count(*), bit_xor(hash(COLUMNS(*))) FROM {table};
