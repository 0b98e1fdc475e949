"""The paper's chromosome-level EDA with PRRT-Connect, on numpy and scipy (no I/O but demo and
arena files)."""
