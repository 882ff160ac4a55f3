"""Check an lmoe recording (`lmoe serve --record DIR`) with pyarrow, as a third-party reader
of the LeRobotDataset v3 layout sees it: every table's schema, the totals of meta/info.json,
the episodes' row ranges, and the recorded extras. Prints one JSON summary line.

usage: recording_check.py DIR
"""

import json
import pathlib
import sys

import pyarrow as pa
import pyarrow.parquet as pq


def main():
    root = pathlib.Path(sys.argv[1])
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0", info["codebase_version"]
    feats = info["features"]
    data = pa.concat_tables([pq.read_table(p) for p in sorted((root / "data").glob("chunk-*/file-*.parquet"))])
    episodes = pa.concat_tables([pq.read_table(p) for p in sorted((root / "meta/episodes").glob("chunk-*/*.parquet"))])
    tasks = pq.read_table(root / "meta/tasks.parquet")
    schema = data.schema

    def is_list_of(name, t):
        f = schema.field(name).type
        return pa.types.is_list(f) and f.value_type == t

    assert data.num_rows == info["total_frames"], (data.num_rows, info["total_frames"])
    assert episodes.num_rows == info["total_episodes"]
    assert tasks.num_rows == info["total_tasks"]
    # pandas reads the task text as the index, as LeRobot expects.
    assert b"pandas" in tasks.schema.metadata and json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    for name, f in feats.items():
        assert name in schema.names, f"feature {name} has no column"
        if f["dtype"] == "image":
            t = schema.field(name).type
            assert pa.types.is_struct(t) and t.field("bytes").type == pa.binary(), t
        elif f["shape"] == [1]:
            want = {"float32": pa.float32(), "int64": pa.int64()}[f["dtype"]]
            assert schema.field(name).type == want, (name, schema.field(name).type)
        else:
            want = {"float32": pa.float32(), "int64": pa.int64()}[f["dtype"]]
            assert is_list_of(name, want), (name, schema.field(name).type)
            lens = set(len(v) for v in data.column(name).to_pylist())
            assert lens == {f["shape"][0]}, (name, lens)
    # Episodes tile the global index without gaps, and each episode's rows are its own.
    rows = episodes.to_pylist()
    at = 0
    idx = data.column("index").to_pylist()
    ep_col = data.column("episode_index").to_pylist()
    for r in sorted(rows, key=lambda r: r["dataset_from_index"]):
        assert r["dataset_from_index"] == at and r["dataset_to_index"] == at + r["length"], r
        span = [i for i, x in enumerate(idx) if r["dataset_from_index"] <= x < r["dataset_to_index"]]
        assert all(ep_col[i] == r["episode_index"] for i in span), r
        at += r["length"]
    assert at == data.num_rows
    assert sorted(idx) == list(range(data.num_rows))
    png = data.column("observation.images.camera").to_pylist()[0]["bytes"]
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    print(json.dumps({
        "rows": data.num_rows,
        "episodes": episodes.num_rows,
        "request_ids": [v & 0xFFFF_FFFF_FFFF_FFFF for v in data.column("lmoe.request_id").to_pylist()],
        "first_chunk": data.column("lmoe.chunk").to_pylist()[0],
        "first_request_id": data.column("lmoe.request_id").to_pylist()[0] & 0xFFFF_FFFF_FFFF_FFFF,
    }))


if __name__ == "__main__":
    main()
