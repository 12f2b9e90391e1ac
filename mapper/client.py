"""The Python client of the mapping service (numpy in, numpy out); see
:mod:`mapper.service.client`."""

from mapper.service.client import IngestResult, MapperClient, MapperRpcError

__all__ = ["IngestResult", "MapperClient", "MapperRpcError"]
