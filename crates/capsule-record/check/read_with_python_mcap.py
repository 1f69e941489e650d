"""Cross-check: read a capsule session file with the reference MCAP library (PyPI `mcap`,
`mcap-protobuf-support`), decoding every message through the schemas embedded in the file.

    pip install mcap mcap-protobuf-support
    python3 crates/capsule-record/check/read_with_python_mcap.py session.mcap

Prints per-topic counts and schema names, the attachments and metadata, and fails if any
message does not decode or log times go backwards. Not part of the test suite (it needs PyPI).
"""
import collections
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path: str) -> None:
    counts = collections.Counter()
    schemas = {}
    last = 0
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            counts[channel.topic] += 1
            schemas[channel.topic] = schema.name
            assert message.log_time >= last, "log times go backwards"
            last = message.log_time
            if channel.topic == "/camera/image" and counts[channel.topic] == 1:
                print("first image:", decoded.format, len(decoded.data), "bytes")
            if channel.topic == "/hall" and counts[channel.topic] == 1:
                print("first hall sample:", len(decoded.values_t), "values,", len(decoded.coil_currents_a), "currents")
        for topic, n in sorted(counts.items()):
            print(f"{topic:24} {schemas[topic]:28} {n}")
        f.seek(0)
        for att in make_reader(f).iter_attachments():
            print("attachment", att.name, att.media_type, len(att.data), "bytes")
        f.seek(0)
        for meta in make_reader(f).iter_metadata():
            print("metadata", meta.name, dict(meta.metadata))
        if summary is not None and summary.statistics is not None:
            print("statistics: messages", summary.statistics.message_count, "chunks", summary.statistics.chunk_count)


if __name__ == "__main__":
    main(sys.argv[1])
