"""The PutEpisodeMedia upload's shape: the header message, then the file's bytes in data
messages of at most 1 MiB (`media_chunks`), and the limits the server checks. Used by
`UspcClient.put_episode_media` and the worker's video recorder (uspc_client.video)."""

from __future__ import annotations

from typing import Any, Iterator

from ._proto.uspc.v1 import uspc_pb2 as pb

CONTENT_TYPE = "video/mp4"  # the one media type the server takes (MP4, H.264 inside)
CHUNK_BYTES = 1 << 20  # the most data one MediaChunk may carry
MAX_MEDIA_BYTES = 64 << 20  # the most a video may be (MediaHeader.size)


def media_chunks(header: Any, data: bytes, chunk_bytes: int = CHUNK_BYTES) -> Iterator[Any]:
    """The PutEpisodeMedia stream: the header (its `size` set to len(data)), then the data in
    messages of at most `chunk_bytes` (1 MiB, the server's limit)."""
    if not 1 <= chunk_bytes <= CHUNK_BYTES:
        raise ValueError(f"chunk_bytes must be 1 to {CHUNK_BYTES}")
    if not 1 <= len(data) <= MAX_MEDIA_BYTES:
        raise ValueError(f"a video must be 1 to {MAX_MEDIA_BYTES} bytes, not {len(data)}")
    h = pb.MediaHeader()
    h.CopyFrom(header)
    h.size = len(data)
    if not h.content_type:
        h.content_type = CONTENT_TYPE
    yield pb.MediaChunk(header=h)
    view = memoryview(data)
    for off in range(0, len(data), chunk_bytes):
        yield pb.MediaChunk(data=bytes(view[off : off + chunk_bytes]))
