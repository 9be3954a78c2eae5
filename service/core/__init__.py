"""bearloc's pure core: numpy + scipy only.

No zenoh, fastapi, files, clocks, logging setup or globals live here, so the
core can be imported, tested and benchmarked alone (a test checks that
importing it loads neither zenoh nor fastapi).
"""
