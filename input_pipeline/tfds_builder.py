"""TFDS builder for SpatialPoint QA records (ArrayRecord, no TensorFlow needed) and the record decoder.

A *sample* is one QA pair on one RGB-D frame, a plain dict:

    {"id": str, "rgb": uint8 [H, W, 3], "depth_mm": uint16 [H, W], "intrinsics": [fx, fy, cx, cy],
     "kind": "touchable" | "air", "subtype": str, "question": str, "answer": str,
     "points": int [N, 3] (u, v, Z), "meta": dict (evaluation metadata, JSON-serialisable)}

`write_dataset` stores samples as TFDS records (images as PNG bytes, so TFDS never needs TensorFlow to encode them),
adding `index`, the sample's position in generation order (TFDS shuffles records by key when writing). The same
builder runs in process or as an Apache Beam pipeline. `RecordSource` reads a split back; `decode_record` turns one raw
record into numpy arrays and names the record and file when something is wrong with it.
"""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import tensorflow_datasets as tfds
from etils import epath
from PIL import Image
from tensorflow_datasets.core import utils as tfds_utils

from sp_jax.errors import UserError

NAME = "spatialpoint"
DATASET_VERSION = "1.0.0"
KINDS = ("touchable", "air")

FEATURES = tfds.features.FeaturesDict(
    {
        "id": tfds.features.Text(),
        "index": tfds.features.Scalar(np.int64),
        "rgb": tfds.features.Image(shape=(None, None, 3), encoding_format="png"),
        "depth_mm": tfds.features.Image(shape=(None, None, 1), dtype=np.uint16, encoding_format="png"),
        "intrinsics": tfds.features.Tensor(shape=(4,), dtype=np.float32),
        "kind": tfds.features.Text(),
        "subtype": tfds.features.Text(),
        "question": tfds.features.Text(),
        "answer": tfds.features.Text(),
        "points": tfds.features.Tensor(shape=(None, 3), dtype=np.int32),
        "meta": tfds.features.Text(),
    }
)
# Images stay PNG bytes on read: TFDS's numpy path cannot decode 16-bit PNGs without OpenCV, and decoding them here
# lets a corrupt image fail with its record id.
DECODERS = {"rgb": tfds.decode.SkipDecoding(), "depth_mm": tfds.decode.SkipDecoding()}


class RecordError(UserError):
    """A record that cannot be encoded or decoded; the message names the record, the field and the file."""


@dataclasses.dataclass(frozen=True)
class SplitSource:
    """One split as `make(item)` over `items`, in order. `make` must be picklable (a module-level function or a
    `functools.partial` of one) so that Beam workers can run it."""

    items: Sequence[Any]
    make: Callable[[Any], Iterable[dict]]


def _as_list(sample: dict) -> list[dict]:
    return [sample]


def samples_source(samples: Sequence[dict]) -> SplitSource:
    """A split made of ready samples (tests, small builds)."""
    return SplitSource(items=list(samples), make=_as_list)


# ---------------------------------------------------------------------------------------------------------- encoding


def png_bytes(image: np.ndarray) -> bytes:
    """PNG-encode uint8 [H, W] / [H, W, 3] or uint16 [H, W] (16-bit greyscale)."""
    buf = io.BytesIO()
    # zlib level 1: a frame is encoded once per QA sample, and level 1 is ~3x faster than PIL's default 6 for ~30%
    # larger files (lossless either way).
    Image.fromarray(image).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def read_png(data: bytes) -> np.ndarray:
    """Decode PNG bytes exactly: 8-bit RGB/greyscale as uint8, 16-bit greyscale as uint16."""
    with Image.open(io.BytesIO(data)) as im:
        im.load()
        if im.mode in ("I;16", "I;16B", "I"):
            return np.asarray(im, dtype=np.uint16)  # PIL's "I" holds 16-bit PNGs widened; values fit uint16
        return np.asarray(im.convert("RGB") if im.mode not in ("L", "RGB") else im)


def encode_sample(sample: Mapping[str, Any], index: int) -> dict[str, Any]:
    """Validate one sample and turn it into the TFDS feature dict (PNG bytes, JSON meta)."""
    sid = sample.get("id", "<no id>")

    def fail(field: str, why: str) -> RecordError:
        return RecordError(f"sample {sid!r}: field {field!r}: {why}")

    for key in ("id", "rgb", "depth_mm", "intrinsics", "kind", "subtype", "question", "answer", "points", "meta"):
        if key not in sample:
            raise fail(key, "missing")
    rgb, depth = np.asarray(sample["rgb"]), np.asarray(sample["depth_mm"])
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise fail("rgb", f"expected uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
    if depth.dtype != np.uint16 or depth.shape != rgb.shape[:2]:
        raise fail("depth_mm", f"expected uint16 {rgb.shape[:2]}, got {depth.dtype} {depth.shape}")
    intrinsics = np.asarray(sample["intrinsics"], np.float32)
    if intrinsics.shape != (4,) or not np.all(np.isfinite(intrinsics)) or np.any(intrinsics[:2] <= 0):
        raise fail("intrinsics", f"expected finite (fx, fy, cx, cy) with fx, fy > 0, got {sample['intrinsics']}")
    if sample["kind"] not in KINDS:
        raise fail("kind", f"expected one of {KINDS}, got {sample['kind']!r}")
    points = np.asarray(sample["points"]).reshape(-1, 3)
    if not np.issubdtype(points.dtype, np.integer):
        raise fail("points", f"expected integer (u, v, Z) triples, got {points.dtype}")
    meta = sample["meta"] if isinstance(sample["meta"], str) else json.dumps(sample["meta"], sort_keys=True)
    return {
        "id": str(sid),
        "index": int(index),
        "rgb": png_bytes(rgb),
        "depth_mm": png_bytes(depth),
        "intrinsics": intrinsics,
        "kind": sample["kind"],
        "subtype": str(sample["subtype"]),
        "question": str(sample["question"]),
        "answer": str(sample["answer"]),
        "points": points.astype(np.int32),
        "meta": meta,
    }


# ----------------------------------------------------------------------------------------------------------- builder


class SpatialPointData(tfds.core.GeneratorBasedBuilder):
    """SpatialPoint QA records. Construct with `sources={split: SplitSource}`; `use_beam=True` generates each split
    with Apache Beam (run it with `download_and_prepare(download_config=DownloadConfig(beam_runner=...))`)."""

    name = NAME
    VERSION = tfds.core.Version(DATASET_VERSION)
    RELEASE_NOTES = {DATASET_VERSION: "QA records: RGB and uint16 depth PNGs, intrinsics, question, answer, points."}

    def __init__(self, *, sources: Mapping[str, SplitSource], use_beam: bool = False, **kwargs: Any):
        self._sources = dict(sources)
        self._use_beam = use_beam
        super().__init__(**kwargs)

    # TFDS finds a builder's file through importlib resources, which fails for this package's `package-dir` mapping
    # (it then wants the `importlib_resources` backport); the builder's own file is the answer.
    @tfds_utils.classproperty
    @classmethod
    def code_path(cls) -> epath.Path:
        return epath.Path(__file__)

    def _info(self) -> tfds.core.DatasetInfo:
        return tfds.core.DatasetInfo(
            builder=self,
            description="SpatialPoint QA samples: touchable and air (u, v, Z) points on RGB-D frames.",
            features=FEATURES,
        )

    def _split_generators(self, dl_manager: tfds.download.DownloadManager) -> dict:
        del dl_manager  # samples come from `sources`, nothing is downloaded
        return {split: self._generate_examples(source) for split, source in self._sources.items()}

    def _generate_examples(self, source: SplitSource):
        return _beam_examples(source) if self._use_beam else _local_examples(source)


def _local_examples(source: SplitSource) -> Iterator[tuple[str, dict]]:
    index = 0
    for item in source.items:
        for sample in source.make(item):
            yield str(sample.get("id")), encode_sample(sample, index)
            index += 1


def _beam_examples(source: SplitSource):
    """The same records as `_local_examples`, built by Beam: samples are made per item in parallel and each gets
    index = (samples of all earlier items) + its position within its item."""
    beam = tfds.core.lazy_imports.apache_beam

    def make_numbered(numbered_item):
        i, item = numbered_item
        return [(i, j, sample) for j, sample in enumerate(source.make(item))]

    def offsets(counts: list[tuple[int, int]]) -> dict[int, int]:
        per_item = dict(counts)
        starts, total = {}, 0
        for i in range(len(source.items)):
            starts[i], total = total, total + per_item.get(i, 0)
        return starts

    def encode(numbered, starts):
        i, j, sample = numbered
        return str(sample.get("id")), encode_sample(sample, starts[i] + j)

    @beam.ptransform_fn
    def generate(pipeline):
        samples = (
            pipeline | "Items" >> beam.Create(list(enumerate(source.items))) | "Make" >> beam.FlatMap(make_numbered)
        )
        starts = (
            samples
            | "ItemOf" >> beam.Map(lambda t: t[0])
            | "Count" >> beam.combiners.Count.PerElement()
            | "Collect" >> beam.combiners.ToList()
            | "Offsets" >> beam.Map(offsets)
        )
        return samples | "Encode" >> beam.Map(encode, starts=beam.pvalue.AsSingleton(starts))

    return generate()  # pylint: disable=no-value-for-parameter


def write_dataset(
    data_dir: str | epath.PathLike,
    sources: Mapping[str, SplitSource],
    *,
    beam_runner: Any = None,
) -> epath.Path:
    """Build the dataset under `data_dir` and return its folder (`data_dir/spatialpoint/1.0.0`). With `beam_runner`
    (e.g. `apache_beam.runners.DirectRunner()`) the splits are generated by Beam; the records are the same."""
    builder = SpatialPointData(
        sources=sources, use_beam=beam_runner is not None, data_dir=str(data_dir), file_format="array_record"
    )
    config = tfds.download.DownloadConfig(beam_runner=beam_runner) if beam_runner is not None else None
    try:
        builder.download_and_prepare(download_config=config)
    except AssertionError as e:  # TFDS's way of refusing a split without records
        if "No examples were yielded" not in str(e):
            raise
        raise UserError(f"{data_dir}: {e} (every input of that split was skipped or made no sample)") from e
    return epath.Path(builder.data_dir)


# ----------------------------------------------------------------------------------------------------------- reading


def _text(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def decode_record(raw: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """One record as read with `DECODERS` (images still PNG bytes) -> numpy arrays; `where` (the file) goes into any
    error. Returns {"id", "index", "rgb" uint8 [H, W, 3], "depth_mm" uint16 [H, W], "intrinsics" float32 [4],
    "kind", "subtype", "question", "answer", "points" int32 [N, 3], "meta" (JSON text)}."""
    rid = _text(raw.get("id", "<no id>"))

    def fail(field: str, why: str) -> RecordError:
        place = f" in {where}" if where else ""
        return RecordError(f"record {rid!r} (index {raw.get('index', '?')}){place}: field {field!r}: {why}")

    images = {}
    for field in ("rgb", "depth_mm"):
        data = raw.get(field)
        if not isinstance(data, bytes):
            raise fail(field, f"expected PNG bytes (read with tfds_builder.DECODERS), got {type(data).__name__}")
        try:
            images[field] = read_png(data)
        except Exception as e:  # PIL raises several unrelated types for a broken file
            raise fail(field, f"corrupt PNG ({e})") from e
    rgb, depth = images["rgb"], images["depth_mm"]
    if rgb.dtype != np.uint8 or rgb.ndim != 3:
        raise fail("rgb", f"expected an 8-bit RGB image, got {rgb.dtype} {rgb.shape}")
    depth = depth[..., 0] if depth.ndim == 3 else depth
    if depth.dtype != np.uint16 or depth.shape != rgb.shape[:2]:
        raise fail("depth_mm", f"expected a 16-bit image of size {rgb.shape[:2]}, got {depth.dtype} {depth.shape}")
    kind = _text(raw.get("kind"))
    if kind not in KINDS:
        raise fail("kind", f"expected one of {KINDS}, got {kind!r}")
    meta = _text(raw.get("meta"))
    try:
        json.loads(meta)
    except json.JSONDecodeError as e:
        raise fail("meta", f"not JSON ({e})") from e
    return {
        "id": rid,
        "index": int(raw["index"]),
        "rgb": rgb,
        "depth_mm": depth,
        "intrinsics": np.asarray(raw["intrinsics"], np.float32),
        "kind": kind,
        "subtype": _text(raw["subtype"]),
        "question": _text(raw["question"]),
        "answer": _text(raw["answer"]),
        "points": np.asarray(raw["points"], np.int32).reshape(-1, 3),
        "meta": meta,
    }


def dataset_folder(path: str | epath.PathLike, flag: str = "dataset") -> epath.Path:
    """The TFDS dataset folder (the one holding `dataset_info.json`) for `path`: either that folder itself or the
    folder `sp-jax data synth|build --out D` wrote (its `tfds/spatialpoint/1.0.0`). Anything else is a UserError
    naming `flag` and what was expected."""
    if not str(path):
        raise UserError(f"{flag} is empty: set it to the folder `sp-jax data synth|build --out D` wrote")
    given = epath.Path(path)
    for candidate in (given, given / "tfds" / NAME / DATASET_VERSION, given / NAME / DATASET_VERSION):
        if (candidate / "dataset_info.json").is_file():
            return candidate
    why = "does not exist" if not given.exists() else "holds no dataset_info.json"
    raise UserError(
        f"{flag} = {str(path)!r}: {why}; expected D (what `sp-jax data synth|build --out D` wrote) or "
        f"D/tfds/{NAME}/{DATASET_VERSION}"
    )


class RecordSource:
    """Random access to one split's decoded records (a grain `RandomAccessDataSource`); errors name the shard file."""

    def __init__(self, dataset_dir: str | epath.PathLike, split: str):
        self.dataset_dir, self.split = dataset_folder(dataset_dir), split
        builder = tfds.builder_from_directory(str(self.dataset_dir))
        if split not in builder.info.splits:
            raise UserError(f"{self.dataset_dir}: no split {split!r} (it has {sorted(builder.info.splits)})")
        self._source = builder.as_data_source(split=split, decoders=DECODERS)
        info = builder.info.splits[split]
        self._files = [str(self.dataset_dir / f) for f in info.filenames]
        self._ends = np.cumsum(info.shard_lengths)

    def __len__(self) -> int:
        return len(self._source)

    def file_of(self, index: int) -> str:
        """The ArrayRecord shard holding record `index`."""
        return self._files[int(np.searchsorted(self._ends, index, side="right"))]

    def __getitem__(self, index: int) -> dict[str, Any]:
        try:
            raw = self._source[index]
        except Exception as e:  # a damaged shard surfaces as protobuf / array_record / TFDS errors
            raise RecordError(f"record at position {index} in {self.file_of(index)}: unreadable ({e})") from e
        return decode_record(raw, where=self.file_of(index))

    def texts(self) -> list[tuple[str, str, str]]:
        """`(id, question, answer)` of every record, without decoding any image (for checks over the whole split)."""
        out = []
        for index in range(len(self)):
            try:
                raw = self._source[index]
            except Exception as e:  # as in __getitem__
                raise RecordError(f"record at position {index} in {self.file_of(index)}: unreadable ({e})") from e
            out.append(tuple(_text(raw.get(k, d)) for k, d in (("id", "<no id>"), ("question", ""), ("answer", ""))))
        return out

    def __repr__(self) -> str:
        return f"RecordSource({str(self.dataset_dir)!r}, split={self.split!r}, n={len(self)})"
