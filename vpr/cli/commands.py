"""Every command's name, the module of `vpr.cli` that registers it, and its one-line summary: what
`vpr --help` lists without importing any command (each loads only when it runs or shows its --help)."""

COMMANDS = {
    "synth": ("synth", "render a synthetic geotagged city (database + query traverse)"),
    "dataset": ("dataset", "inspect a dataset, or split one into database and queries"),
    "index": ("index", "build a versioned index from a dataset"),
    "query": ("query", "find the places that match a photo (or every photo of a folder)"),
    "eval": ("evaluate", "recall@N, PR and latency of a query set against an index"),
    "sfm": ("sfm", "build a COLMAP sparse model from a folder of photos (for vpr index --sfm)"),
    "loops": ("loops", "find where a traverse revisits a place (loop closures, verified geometrically)"),
    "train": (
        "train",
        "fine-tune the learned descriptor on your own places (weakly supervised; needs torch)",
    ),
    "export": ("train", "export a trained descriptor to a single ONNX file (for vpr index --model)"),
    "models": (
        "models",
        "export a torch global descriptor to ONNX with its model card (for vpr index --model)",
    ),
    "serve": ("serve", "serve an index over HTTP (API + web page)"),
    "compact": ("compact", "fold added/removed images into a new index version"),
    "images": ("images", "add, remove, list the images of an index; export its descriptors"),
    "versions": ("images", "list the versions of an index, or prune old ones"),
}


def summary(command: str) -> str:
    return COMMANDS[command][1]
