"""vpr.datasets.msls: Mapillary SLS cities."""

from vpr.datasets import ground_truth, load_dataset


def test_msls_city(tmp_path):
    for part, keys in (("database", ["k1", "k2"]), ("query", ["k3"])):
        d = tmp_path / "melbourne" / part
        d.mkdir(parents=True)
        post = ["key,easting,northing,night,view_direction"] + [
            f"{k},{320000 + i * 50},{5810000},0,Forward" for i, k in enumerate(keys)
        ]
        raw = ["key,lon,lat,ca,captured_at,pano"] + [f"{k},144.9,-37.8,90,1500000000,False" for k in keys]
        (d / "postprocessed.csv").write_text("\n".join(post) + "\n")
        (d / "raw.csv").write_text("\n".join(raw) + "\n")
    ds = load_dataset(tmp_path / "melbourne")
    assert ds.format == "msls" and len(ds.database) == 2 and len(ds.queries) == 1
    assert ds.database[0].path.name == "k1.jpg" and ds.database[0].heading == 90.0
    assert ground_truth(ds, 25)[0].tolist() == [0]
