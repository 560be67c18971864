"""Read a demo library written by mp-ingest with pyarrow and DuckDB, as a
user would, and check the documented schema (library/README.md).

usage: python read_library.py LIBRARY_DIR EXPECTED_ROWS
"""
import sys

import duckdb
import pyarrow as pa
import pyarrow.dataset as ds

SCHEMA = {
    "episode": pa.string(), "source": pa.string(), "source_hash": pa.string(),
    "step": pa.uint32(), "phase": pa.string(), "key": pa.string(),
    "object": pa.string(), "placement": pa.string(),
    "a_points": pa.list_(pa.list_(pa.float32(), 3)), "a_colors": pa.list_(pa.list_(pa.uint8(), 3)),
    "b_points": pa.list_(pa.list_(pa.float32(), 3)), "b_colors": pa.list_(pa.list_(pa.uint8(), 3)),
    "t_a": pa.list_(pa.float64(), 16), "t_b": pa.list_(pa.float64(), 16),
    "voxel": pa.float64(), "created_at": pa.timestamp("ms", tz="UTC"), "tool_version": pa.string(),
}


def main(root, expected_rows):
    table = ds.dataset(root, format="parquet", partitioning="hive").to_table()
    assert table.num_rows == expected_rows, (table.num_rows, expected_rows)
    for name, typ in SCHEMA.items():
        field = table.schema.field(name)
        assert field.type.equals(typ, check_metadata=False) or str(field.type).replace("item", "element") == str(typ).replace("item", "element"), (name, field.type, typ)
    assert "task" in table.schema.names
    phases = set(table.column("phase").to_pylist())
    assert phases == {"pick", "preplace", "place"}, phases
    rows = duckdb.sql(
        f"select task, count(*) as n from read_parquet('{root}/**/*.parquet', hive_partitioning=true) group by all order by task"
    ).fetchall()
    assert sum(n for _, n in rows) == expected_rows, rows
    print(f"library: {table.num_rows} rows, {len(rows)} tasks: {rows}")


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]))
