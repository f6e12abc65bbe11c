"""Coverage-guided fuzzing (atheris/libFuzzer) of the expert-file validators.

The registry validates uploads and the robot validates loads with the same
functions (`manager.format`), so one harness covers both sides. Any exception
other than a `FormatError` is a crash; libFuzzer's -rss_limit_mb and -timeout
catch unbounded allocation and hangs.

    .venv/bin/python fuzz/fuzz_format.py -atheris_runs=200000 -rss_limit_mb=1024 -timeout=5 [corpus_dir]
"""

from __future__ import annotations

import atexit
import json
import signal
import struct
import sys

import atheris

with atheris.instrument_imports():
    from manager.errors import FormatError
    from manager.format import ExpertMetadata, inspect_expert, parse_header


def _structured(fdp: atheris.FuzzedDataProvider) -> bytes:
    """A header shaped like a real one, so the fuzzer gets past JSON parsing quickly."""
    header: dict[str, object] = {}
    for i in range(fdp.ConsumeIntInRange(0, 4)):
        name = fdp.PickValueInList(["m.lora_A", "m.lora_B", "x.lora_A", "x.lora_B", "s.weight", f"t{i}"])
        shape = [fdp.ConsumeIntInRange(0, 9) for _ in range(fdp.ConsumeIntInRange(0, 3))]
        start = fdp.ConsumeIntInRange(0, 64)
        header[name] = {
            "dtype": fdp.PickValueInList(["F32", "F16", "BF16", "I8", "F8_E4M3", "bogus"]),
            "shape": shape,
            "data_offsets": [start, start + fdp.ConsumeIntInRange(0, 300)],
        }
    if fdp.ConsumeBool():
        header["__metadata__"] = {
            k: fdp.ConsumeUnicodeNoSurrogates(12)
            for k in fdp.PickValueInList([["rank"], ["alpha", "rank"], ["target_modules", "modules_to_save"], ["tags"]])
        }
    raw = json.dumps(header).encode()
    return struct.pack("<Q", len(raw)) + raw + fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 400))


def TestOneInput(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    mode = fdp.ConsumeIntInRange(0, 2)
    try:
        if mode == 0:
            inspect_expert(parse_header(fdp.ConsumeBytes(len(data))), require=())
        elif mode == 1:
            inspect_expert(parse_header(_structured(fdp)), require=())
        else:
            text = fdp.ConsumeUnicodeNoSurrogates(len(data))
            try:
                value = json.loads(text)
            except ValueError:
                return
            if isinstance(value, dict):
                ExpertMetadata.from_mapping(value)
    except FormatError:
        pass


def _disarm_timeout_alarm() -> None:
    # With -timeout, libFuzzer re-arms SIGALRM every timeout/2+1 s and atheris handles it through a Python
    # handler. Python resets that handler to the default (terminate) during finalisation, so an alarm that
    # fires while a finished run tears down kills it with SIGALRM after "Done": cancel the timer first.
    signal.setitimer(signal.ITIMER_REAL, 0)
    signal.signal(signal.SIGALRM, signal.SIG_IGN)


def main() -> None:
    atheris.Setup(sys.argv, TestOneInput)
    atexit.register(_disarm_timeout_alarm)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
