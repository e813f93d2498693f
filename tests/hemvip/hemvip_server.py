"""Runs a local HEMVIP copy's own back end (its ``main.py``) for the hemvip tier, on 127.0.0.1.

Started by :mod:`tests.hemvip.live` with the interpreter that has HEMVIP's dependencies
(``requirements/hemvip-live.txt``), in the HEMVIP folder (main.py reads ``configs/``, ``lib/``
and ``design/`` relative to it)::

    python hemvip_server.py HEMVIP_DIR PORT TEST_ID CODE

HEMVIP connects to ``mongodb://db:27017``; here ``pymongo.MongoClient`` is replaced, before
main.py is imported, by one in-memory ``mongomock`` client that main.py and
``tools/export_data.py`` share. The completion code that ``/save`` returns (main.py reads it
from the ``codes`` collection, as a HEMVIP operator stores it) is inserted for TEST_ID.
Commands on stdin, one a line, each answered with one line on stdout:

    export DIR    run HEMVIP's tools/export_data.py TEST_ID in DIR (it writes DIR/output.json)
    export-as-json FILE
                  export_data.py's loop (the test's sessions from ``responses``, ``_id`` as a
                  string) written with ``json.dump(..., default=str)``: the script itself stops
                  with a TypeError at the ``ended`` datetime that main.py's /save adds
    dump FILE     every collection as JSON (datetimes and ObjectIds as strings), for the record
    quit          stop the server

Nothing of HEMVIP is in this file; it only imports the copy it is pointed at.
"""

import json
import os
import runpy
import sys
import threading
import time
import traceback


def main() -> int:
    tree, port, test_id, code = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
    import mongomock
    import pymongo
    import uvicorn

    client = mongomock.MongoClient()
    pymongo.MongoClient = lambda *args, **kwargs: client  # main.py and export_data.py: `from pymongo import MongoClient`
    os.environ.setdefault("MONGO_USERNAME", "hemvip-tier")
    os.environ.setdefault("MONGO_PASSWORD", "hemvip-tier")
    os.chdir(tree)
    sys.path.insert(0, tree)
    import main as hemvip_main  # HEMVIP's own back end

    client.test_database.codes.insert_one({"testId": test_id, "code": code})
    server = uvicorn.Server(uvicorn.Config(hemvip_main.app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            print("error: HEMVIP's main.py did not start", flush=True)
            return 1
        time.sleep(0.05)
    print("ready", flush=True)
    for line in sys.stdin:
        cmd, _, arg = line.strip().partition(" ")
        if cmd == "export":
            argv, cwd = sys.argv, os.getcwd()
            try:
                sys.argv = ["export_data.py", test_id]
                os.chdir(arg)
                runpy.run_path(os.path.join(tree, "tools", "export_data.py"), run_name="__main__")
                print("exported", flush=True)
            except Exception as err:  # noqa: BLE001 - reported to the harness, which records it
                print("export failed: " + traceback.format_exception_only(type(err), err)[-1].strip(), flush=True)
            finally:
                sys.argv = argv
                os.chdir(cwd)
        elif cmd == "export-as-json":
            output = []
            for response in client.test_database.responses.find({"testId": test_id}):
                response["_id"] = str(response["_id"])
                output.append(response)
            with open(arg, "w", encoding="utf-8") as f:
                json.dump(output, f, indent=4, default=str)
            print("exported", flush=True)
        elif cmd == "dump":
            db = client.test_database
            data = {name: list(db[name].find()) for name in sorted(db.list_collection_names())}
            with open(arg, "w", encoding="utf-8") as f:
                json.dump(data, f, indent=2, default=str)
            print("dumped", flush=True)
        elif cmd == "quit":
            break
    server.should_exit = True
    thread.join(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
