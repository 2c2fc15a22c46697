# pinocchio's Python bindings are compiled and ship no type stubs, so pyright cannot see their
# names: this stub types every attribute of the module as Any.
from typing import Any

def __getattr__(name: str) -> Any: ...
