"""The split writer's failed writes (no ROS): each one raises BagWriteError with the path and
the reason, stops the writer, and leaves a bag whose metadata counts exactly what rosbags
(and the mcap reader) read from it; ``received == recorded + lost`` throughout."""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Writer

from couch_sim.bags import storage
from couch_sim.bags.storage import SplitBagWriter, error_reason, jazzy_typestore
from couch_sim.bags.storage import mcap_message_count as mcap_count
from couch_sim.errors import BagError, BagWriteError

STORE = jazzy_typestore()
STRING = 'std_msgs/msg/String'
T0_NS = 10**18
STEP_NS = 100_000_000  # 10 messages a second: a split of 1 s holds 10


def cdr(k: int) -> bytes:
    return bytes(STORE.serialize_cdr(STORE.types[STRING](f'm{k}'), STRING))


def metadata(bag: Path) -> dict:
    return yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']


def read_back(bag: Path) -> list[str]:
    with AnyReader([bag], default_typestore=STORE) as reader:
        return [reader.deserialize(raw, c.msgtype).data for c, _, raw in reader.messages()]


def assert_consistent(writer: SplitBagWriter, bag: Path) -> list[str]:
    """The bag holds what its metadata counts and the writer says it recorded; every message
    received is recorded or lost; the folder holds nothing else; the scratch is gone."""
    assert writer.received_messages == writer.recorded_messages + writer.lost_messages
    assert writer.pending_messages == 0
    info = metadata(bag)
    back = read_back(bag)
    assert len(back) == info['message_count'] == writer.recorded_messages
    assert sum(t['message_count'] for t in info['topics_with_message_count']) == len(back)
    assert sorted(p.name for p in bag.iterdir()) == sorted(['metadata.yaml',
                                                            *info['relative_file_paths']])
    if writer.storage == 'mcap':
        assert mcap_count(bag) == len(back)
    assert not list(bag.parent.glob(f'.{bag.name}.recording-*'))
    return back


def write_until_failure(writer: SplitBagWriter, count: int) -> tuple[int, BagWriteError]:
    """Write ``count`` messages at 10 Hz until one raises; (how many went in, the error)."""
    for k in range(count):
        try:
            writer.write('/a', T0_NS + k * STEP_NS, cdr(k))
        except BagWriteError as err:
            return k, err
    raise AssertionError(f'no write of {count} failed')


@pytest.mark.parametrize('storage_id', ['mcap', 'sqlite3'])
def test_a_split_that_cannot_close_stops_the_writer_and_is_counted_lost(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, storage_id: str) -> None:
    bag = tmp_path / 'bag'
    writer = SplitBagWriter(bag, storage_id, split_duration_s=1.0)
    writer.add_topic('/a', STRING)
    closes = [0]
    real_close = Writer.close

    def close(self: Writer) -> None:
        closes[0] += 1
        if closes[0] == 3:  # the third split: the disk is full
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_close(self)

    monkeypatch.setattr(Writer, 'close', close)
    k, err = write_until_failure(writer, 100)
    # Splits 0 and 1 closed (20 messages); split 2's close failed as message 30 came.
    assert k == 30
    assert 'split_2' in err.path and 'cannot close split 2' in err.reason
    assert '[Errno 28] No space left on device (ENOSPC)' in err.reason
    assert str(err) == f'{err.path}: {err.reason}'
    assert writer.failure is err
    assert (writer.received_messages, writer.recorded_messages, writer.lost_messages) == (31, 20, 11)
    assert any('removed the unfinished split' in n and '10 messages lost' in n
               for n in writer.notes), writer.notes
    # Nothing more goes in, and every refusal counts as lost.
    with pytest.raises(BagWriteError):
        writer.write('/a', T0_NS + 31 * STEP_NS, cdr(31))
    writer.close()
    writer.close()  # idempotent, and raises nothing more
    assert writer.lost_messages == 12
    assert assert_consistent(writer, bag) == [f'm{i}' for i in range(20)]


def test_a_bag_file_that_cannot_be_moved_in_is_lost_not_listed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bag = tmp_path / 'bag'
    writer = SplitBagWriter(bag, split_duration_s=1.0)
    writer.add_topic('/a', STRING)
    real_replace = os.replace

    def replace(src: str | Path, dst: str | Path) -> None:
        if str(dst).endswith('bag_1.mcap'):
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        real_replace(src, dst)

    monkeypatch.setattr(storage.os, 'replace', replace)
    k, err = write_until_failure(writer, 100)
    assert k == 20 and err.path == str(bag / 'bag_1.mcap')
    assert 'cannot move split 1 into the bag' in err.reason and 'EIO' in err.reason
    writer.close()
    assert (writer.recorded_messages, writer.lost_messages) == (10, 11)
    assert assert_consistent(writer, bag) == [f'm{i}' for i in range(10)]


def test_metadata_that_cannot_be_written_takes_its_file_out_of_the_bag(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bag = tmp_path / 'bag'
    writer = SplitBagWriter(bag, split_duration_s=1.0)
    writer.add_topic('/a', STRING)
    real_write_text = Path.write_text
    writes = [0]

    def write_text(self: Path, *args: object, **kwargs: object) -> int:
        if self.name == '.metadata.yaml.tmp' and self.parent == bag:
            writes[0] += 1
            if writes[0] == 3:  # after split 0, after split 1; then split 2 fails
                real_write_text(self, 'rosbag2_bagfile_in')  # a partial write, as on ENOSPC
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write_text(self, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(Path, 'write_text', write_text)
    k, err = write_until_failure(writer, 100)
    assert k == 30 and err.path == str(bag / 'metadata.yaml')
    assert err.reason.startswith('cannot write it: [Errno 28]')
    assert any(f'removed {bag / "bag_2.mcap"} (10 messages lost)' in n for n in writer.notes)
    assert not any('unfinished split' in n for n in writer.notes), writer.notes  # said once
    writer.close()
    assert (writer.received_messages, writer.recorded_messages, writer.lost_messages) == (31, 20, 11)
    # The metadata is the one of before, whole: it lists the two files that are there.
    assert metadata(bag)['relative_file_paths'] == ['bag_0.mcap', 'bag_1.mcap']
    assert assert_consistent(writer, bag) == [f'm{i}' for i in range(20)]


def test_a_message_that_cannot_be_written_is_lost_with_its_split(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bag = tmp_path / 'bag'
    writer = SplitBagWriter(bag, split_duration_s=1.0)
    writer.add_topic('/a', STRING)
    real_write = Writer.write
    count = [0]

    def write(self: Writer, *args: object) -> None:
        count[0] += 1
        if count[0] == 15:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        real_write(self, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(Writer, 'write', write)
    k, err = write_until_failure(writer, 100)
    assert k == 14 and 'cannot write a message of /a' in err.reason and 'EIO' in err.reason
    writer.close()
    # Messages 10-13 were in the split that failed; message 14 failed itself.
    assert (writer.received_messages, writer.recorded_messages, writer.lost_messages) == (15, 10, 5)
    assert assert_consistent(writer, bag) == [f'm{i}' for i in range(10)]


def test_the_last_split_failing_at_close_raises_once(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bag = tmp_path / 'bag'
    writer = SplitBagWriter(bag, split_duration_s=1.0)
    writer.add_topic('/a', STRING)
    for k in range(15):
        writer.write('/a', T0_NS + k * STEP_NS, cdr(k))
    assert writer.pending_messages == 5
    monkeypatch.setattr(Writer, 'close', lambda self: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))))
    with pytest.raises(BagWriteError, match=r'split_1.*cannot close split 1.*ENOSPC'):
        writer.close()
    writer.close()
    assert (writer.recorded_messages, writer.lost_messages) == (10, 5)
    assert assert_consistent(writer, bag) == [f'm{i}' for i in range(10)]


def test_a_removed_bag_folder_is_a_failed_write_and_not_made_again(tmp_path: Path) -> None:
    bag = tmp_path / 'bag'
    writer = SplitBagWriter(bag, split_duration_s=1.0)
    writer.add_topic('/a', STRING)
    for k in range(25):
        writer.write('/a', T0_NS + k * STEP_NS, cdr(k))
    shutil.rmtree(bag)
    k, err = write_until_failure(writer, 100)
    assert err.path == str(bag / 'bag_2.mcap') and 'ENOENT' in err.reason
    writer.close()
    assert not bag.exists()
    # Nothing is in a bag any more: every message received is lost, and said so.
    assert writer.recorded_messages == 0 and writer.lost_messages == writer.received_messages > 0
    assert any('the bag folder' in n and 'is gone' in n and '20 messages' in n
               for n in writer.notes), writer.notes
    assert not list(tmp_path.glob('.bag.recording-*'))


def test_a_bag_that_cannot_be_created_is_a_write_error(tmp_path: Path) -> None:
    parent = tmp_path / 'ro'
    parent.mkdir()
    (parent / 'file').write_text('')
    with pytest.raises(BagWriteError, match='cannot create the bag folder') as caught:
        SplitBagWriter(parent / 'file' / 'bag')
    assert isinstance(caught.value, BagError)
    assert caught.value.path == str(parent / 'file' / 'bag')


def test_error_reason_names_the_errno_and_bounds_the_text() -> None:
    assert error_reason(OSError(errno.ENOSPC, 'No space left on device')) == \
        '[Errno 28] No space left on device (ENOSPC)'
    long = error_reason(RuntimeError('x' * 1000 + '\nsecond line'))
    assert len(long) == 300 and long.startswith('RuntimeError: xxx') and long.endswith('...')
    err = BagWriteError('/a/b', 'why')
    import pickle

    assert pickle.loads(pickle.dumps(err)).path == '/a/b'
