"""The project's file formats, one concept per module (nothing here runs a job; the jobs import these).

- :mod:`~cnmprep.formats.schema`: the shard layout (format name, versions, the datasets and attributes), the
  stored encodings of depth and of the CNM (:func:`~cnmprep.formats.schema.quantize_depth`,
  :func:`~cnmprep.formats.schema.cnm_from_planes`).
- :mod:`~cnmprep.formats.color`: how a shard stores colour (JPEG or PNG bytes, raw arrays).
- :mod:`~cnmprep.formats.writer`: :class:`~cnmprep.formats.writer.ShardWriter` (atomic, frame by frame).
- :mod:`~cnmprep.formats.reader`: :class:`~cnmprep.formats.reader.Shard`, :func:`~cnmprep.formats.reader.open_shard`.
- :mod:`~cnmprep.formats.structure`: the structure checks a shard passes when it is opened.
- :mod:`~cnmprep.formats.verify`: :func:`~cnmprep.formats.verify.verify_shard` (``cnmprep verify``).
- :mod:`~cnmprep.formats.manifest`: a shard folder's ``manifest.json``, resume checks, listing shards.
- :mod:`~cnmprep.formats.predictions`: the predictions file of ``cnmnet infer`` and its one reader.
- :mod:`~cnmprep.formats.splits`: split lists (named protocols and split files).
"""

__all__: list[str] = []
