"""Foxglove messages back from their bytes, by the protobuf schema their channel carries
(an MCAP file's schema record, or a WebSocket server's advertisement): what a reader of
the view's recordings needs, with no generated code."""

from __future__ import annotations

from functools import lru_cache

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


@lru_cache(maxsize=64)
def message_class(schema_name: str, schema_data: bytes):
    """The protobuf class of ``schema_name`` (e.g. ``foxglove.VoxelGrid``) from a
    serialised ``FileDescriptorSet``."""
    files = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))


def decode(schema_name: str, schema_data: bytes, payload: bytes):
    """One message of ``schema_name`` from its protobuf bytes."""
    return message_class(schema_name, bytes(schema_data)).FromString(bytes(payload))
