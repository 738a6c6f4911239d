"""rosbag2 bags with the ``rosbags`` library: a crash-tolerant split writer and a replay source.

- :class:`SplitBagWriter` writes a rosbag2 bag (metadata version 9, Jazzy; MCAP by default,
  SQLite3 on request) as a sequence of storage files ``<name>_<k>.mcap`` in one bag folder,
  like rosbag2's ``max_bag_duration`` / ``max_bag_size`` splitting. rosbags' writers are not
  crash-safe (the MCAP index and the SQLite3 commit happen at close), so each split is a
  writer of its own in a scratch folder; when it closes, its storage file moves into the bag
  and ``metadata.yaml`` is rewritten (atomically) to list every closed file. A SIGKILL loses
  only the split being written: at most ``split_duration_s`` of messages.
- :class:`BagSource` reads any rosbag2 bag for replay (raw CDR, connections, times), including
  split bags and metadata versions 4–9, and fails with the topic and the reason for what it
  cannot read (a type it does not know, a definition that does not parse), instead of
  playing nothing. Old bags whose folder yields no messages because their metadata's QoS
  does not match their storage (a rosbags quirk on metadata v4) are read file by file.
- :func:`select_topics` chooses which of a bag's topics :class:`BagSource` plays: the ones
  named, or, when none is, every topic but those held back (a replay's command topics), and
  says which it left out and why (:class:`TopicSelection`).
- :func:`read_ahead` reads any such stream in a thread of its own, a bounded way ahead of
  the one who plays it: a replay's thread then never waits for a chunk of the bag to be
  read (2.6-5.7 ms each, every 3 750 messages of a 1 kHz bag).

Pure code (no rclpy, no clock).
"""

from __future__ import annotations

import errno
import os
import queue
import shutil
import threading
from collections.abc import Collection, Generator, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple, TypeVar

import yaml
from rosbags.interfaces import Connection, ConnectionExtRosbag2
from rosbags.rosbag2 import Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.msg import get_types_from_msg

from couch_sim.errors import BagError, BagWriteError

# PyYAML's libyaml (C) loader and dumper where the wheel has them: a split of the recorder
# reads the split's metadata and writes the bag's at every split (0.9 s in the room), and
# the pure-Python ones took a third of a split's CPU (about 60 ms of 200 ms here), more as
# the bag's file list grew.
_LOADER = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
_DUMPER = getattr(yaml, 'CSafeDumper', yaml.SafeDumper)

STORAGES = {'mcap': (StoragePlugin.MCAP, '.mcap'), 'sqlite3': (StoragePlugin.SQLITE3, '.db3')}


def jazzy_typestore() -> Any:
    return get_typestore(Stores.ROS2_JAZZY)


@dataclass
class _Topic:
    name: str
    msgtype: str
    qos: Sequence[Any]
    count: int = 0


@dataclass
class WriterStats:
    #: Messages handed to the writer, per topic: in the bag, in the split being written, or
    #: lost to a failed write.
    messages: dict[str, int] = field(default_factory=dict)
    bytes_written: int = 0
    files: list[str] = field(default_factory=list)


#: The scratch folder of a bag being written: ``.<bag name>.recording-<writer pid>``.
SCRATCH_MARK = '.recording-'
#: The longest an error's own text is quoted in a BagWriteError, characters.
REASON_CHARS = 300


def error_reason(err: BaseException) -> str:
    """An error as one line of at most ``REASON_CHARS`` characters: an OSError's number, name
    and text (``[Errno 28] No space left on device (ENOSPC)``), else its type and message
    (rosbags' and sqlite3's errors)."""
    if isinstance(err, OSError) and err.errno is not None:
        text = f'[Errno {err.errno}] {err.strerror} ({errno.errorcode.get(err.errno, "?")})'
    else:
        text = f'{type(err).__name__}: {err}'
    line = ' '.join(text.split())
    return line if len(line) <= REASON_CHARS else line[:REASON_CHARS - 3] + '...'


def _remove_tree(path: Path) -> None:
    """Remove a folder (or file) that may be gone already.

    Raises:
        BagWriteError: it is there and cannot be removed.
    """
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    except FileNotFoundError:
        pass
    except OSError as err:
        raise BagWriteError(path, f'cannot remove it: {error_reason(err)}') from err


def _clear_dead_scratch(parent: Path) -> list[str]:
    """Remove scratch folders in ``parent`` whose writer process is gone; what could not be
    removed, said in a line each (left behind: no data of this bag is lost by it)."""
    problems = []
    for folder in parent.glob(f'.*{SCRATCH_MARK}*'):
        pid = folder.name.rpartition(SCRATCH_MARK)[2]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            try:
                _remove_tree(folder)
            except BagWriteError as err:
                problems.append(f'the scratch folder of a writer that died is left: {err}')
        except PermissionError:
            pass  # alive, someone else's
    return problems


class SplitBagWriter:
    """A rosbag2 bag written in closed splits; see the module docstring.

    A write that fails (the split cannot be opened, written, closed or moved into the bag, the
    bag's ``metadata.yaml`` cannot be written, a scratch folder cannot be removed) raises
    :class:`BagWriteError` with the path and the reason, and the writer stops there: the split
    being written is given up (its partial file removed: rosbags could not read it) and its
    messages are lost, every later ``write`` is refused, and the bag keeps the files closed
    before, each listed in ``metadata.yaml`` with the counts a reader finds in it.
    ``received_messages == recorded_messages + pending_messages + lost_messages`` at every
    moment; after ``close()`` nothing is pending. ``notes`` says what the writer did about a
    failure (what it removed, what it could not).
    """

    def __init__(self, path: str | Path, storage: str = 'mcap', split_duration_s: float = 1.0,
                 split_size_bytes: int = 0) -> None:
        self.path = Path(path)
        if storage not in STORAGES:
            raise BagError(f'unknown storage {storage!r}; expected {", ".join(STORAGES)}')
        if self.path.exists():
            raise BagError(f'{self.path} exists; a bag is written into a new folder')
        if not split_duration_s > 0.0:
            raise BagError(f'split duration must be > 0 s, got {split_duration_s}')
        self.storage = storage
        self.plugin, self.suffix = STORAGES[storage]
        self.split_ns = int(split_duration_s * 1e9)
        self.split_size_bytes = split_size_bytes
        self.typestore = jazzy_typestore()
        #: The first failed write, once there was one: the writer takes nothing after it.
        self.failure: BagWriteError | None = None
        #: What the writer did about a failure, or could not do, a line each.
        self.notes: list[str] = []
        try:
            self.path.mkdir(parents=True)
        except OSError as err:
            raise BagWriteError(self.path, f'cannot create the bag folder: '
                                f'{error_reason(err)}') from err
        # The split being written lives beside the bag, not in it: a SIGKILL must leave the
        # bag folder a bag. A writer that starts clears what dead writers left beside it.
        self.notes += _clear_dead_scratch(self.path.parent)
        self._scratch = self.path.parent / f'.{self.path.name}{SCRATCH_MARK}{os.getpid()}'
        _remove_tree(self._scratch)
        try:
            self._scratch.mkdir()
        except OSError as err:
            raise BagWriteError(self._scratch, f'cannot create the scratch folder: '
                                f'{error_reason(err)}') from err
        self._topics: dict[str, _Topic] = {}
        self._files: list[dict] = []  # the files metadata.yaml lists, as it lists them
        self._file_counts: list[dict[str, int]] = []  # messages per topic in each of them
        self._topic_metadata: dict[str, dict] = {}
        self._writer: Writer | None = None
        self._connections: dict[str, Connection] = {}
        self._split_start_ns: int | None = None
        self._split_bytes = 0
        self._split_counts: dict[str, int] = {}  # messages per topic in the split being written
        self._index = 0
        self._closed = False
        self.stats = WriterStats()
        self._write_metadata(self._files, self._file_counts)

    # -- counts
    @property
    def received_messages(self) -> int:
        """Every message handed to ``write``."""
        return sum(self.stats.messages.values())

    @property
    def recorded_messages(self) -> int:
        """The messages in the bag's closed files: what ``metadata.yaml`` counts."""
        return sum(sum(counts.values()) for counts in self._file_counts)

    @property
    def pending_messages(self) -> int:
        """The messages of the split being written (in the bag once it closes)."""
        return sum(self._split_counts.values())

    @property
    def lost_messages(self) -> int:
        """The messages handed to ``write`` that are neither in the bag nor pending: those of a
        split that failed, and those refused after a failure."""
        return self.received_messages - self.recorded_messages - self.pending_messages

    def recorded_by_topic(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for file_counts in self._file_counts:
            for topic, count in file_counts.items():
                counts[topic] = counts.get(topic, 0) + count
        return counts

    # -- topics
    def add_topic(self, name: str, msgtype: str, qos: Sequence[Any] = ()) -> None:
        """Declare a topic (its type must be known to the Jazzy typestore).

        Raises:
            BagError: the type is not known (the topic is not added).
            BagWriteError: the split being written could not take it (the writer stops).
        """
        if name in self._topics:
            return
        if msgtype not in self.typestore.fielddefs:
            raise BagError(f'topic {name}: type {msgtype} is not a Jazzy message type known '
                           'to rosbags')
        self._topics[name] = _Topic(name, msgtype, tuple(qos))
        self.stats.messages[name] = 0
        if self._writer is not None:
            try:
                self._add_connection(self._topics[name])
            except Exception as err:  # noqa: BLE001 - rosbags and sqlite3 raise several types
                raise self._fail(BagWriteError(self._split_file(), f'cannot add topic {name} '
                                               f'to split {self._index}: {error_reason(err)}')) from err

    def _add_connection(self, topic: _Topic) -> None:
        assert self._writer is not None
        self._connections[topic.name] = self._writer.add_connection(
            topic.name, topic.msgtype, typestore=self.typestore, offered_qos_profiles=topic.qos)

    # -- writing
    def _split_folder(self) -> Path:
        return self._scratch / f'split_{self._index}'

    def _split_file(self) -> Path:
        return self._split_folder() / f'split_{self._index}{self.suffix}'

    def _open_split(self, t_ns: int) -> None:
        folder = self._split_folder()
        try:
            _remove_tree(folder)  # what an interrupted opening left
            writer = Writer(folder, version=9, storage_plugin=self.plugin)
            writer.open()
        except BagWriteError as err:
            raise self._fail(err) from err
        except Exception as err:  # noqa: BLE001 - rosbags and sqlite3 raise several types
            raise self._fail(BagWriteError(folder, f'cannot open split {self._index}: '
                                           f'{error_reason(err)}')) from err
        self._writer = writer  # only once it is open: an interrupt in open() leaves none
        self._connections = {}
        self._split_start_ns = t_ns
        self._split_bytes = 0
        self._split_counts = {}
        try:
            for topic in self._topics.values():
                self._add_connection(topic)
        except Exception as err:  # noqa: BLE001 - rosbags and sqlite3 raise several types
            raise self._fail(BagWriteError(self._split_file(), f'cannot open split '
                                           f'{self._index}: {error_reason(err)}')) from err

    def write(self, topic: str, t_ns: int, raw: bytes) -> None:
        """Write one serialized (CDR) message received at ``t_ns``.

        Raises:
            BagError: the topic was not added.
            BagWriteError: the message could not be written, or the split before it could
                not be closed, or the writer failed before (the message is counted as lost).
        """
        if topic not in self._topics:
            raise BagError(f'topic {topic} was not added')
        self.stats.messages[topic] += 1  # received: from here on in the bag, pending or lost
        if self.failure is not None:
            raise self.failure
        if self._writer is not None and self._split_start_ns is not None and (
                t_ns - self._split_start_ns >= self.split_ns
                or (self.split_size_bytes and self._split_bytes >= self.split_size_bytes)):
            self._close_split()
        if self._writer is None:
            self._open_split(t_ns)
        assert self._writer is not None
        try:
            self._writer.write(self._connections[topic], t_ns, raw)
        except Exception as err:  # noqa: BLE001 - rosbags and sqlite3 raise several types
            raise self._fail(BagWriteError(self._split_file(), f'cannot write a message of '
                                           f'{topic}: {error_reason(err)}')) from err
        self._topics[topic].count += 1
        self._split_counts[topic] = self._split_counts.get(topic, 0) + 1
        self._split_bytes += len(raw)
        self.stats.bytes_written += len(raw)

    def _fail(self, err: BagWriteError) -> BagWriteError:
        """Stop the writer at its first failed write ``err`` (returned, to be raised): give up
        the split being written, whose partial file no reader could read."""
        if self.failure is None:
            self.failure = err
        self._abandon_split()
        return err

    def _abandon_split(self) -> None:
        """Drop the split being written (its messages become lost) and its scratch folder."""
        folder = self._split_folder()
        writer, self._writer = self._writer, None
        pending = self.pending_messages
        self._split_counts = {}
        self._split_start_ns = None
        if writer is not None:
            try:
                writer.abort()  # closes its file without writing more: frees the space
            except Exception as err:  # noqa: BLE001 - the split is given up either way
                self.notes.append(f'closing the split given up failed too: {error_reason(err)}')
        if folder.exists():
            try:
                _remove_tree(folder)
                if pending:
                    self.notes.append(f'removed the unfinished split {folder} ({pending} '
                                      'messages lost): no reader could read it')
            except BagWriteError as err:
                self.notes.append(f'the scratch folder of split {self._index} is left: {err}')
        self._index += 1

    def _close_split(self) -> None:
        writer = self._writer
        if writer is None:
            return
        index, folder = self._index, self._split_folder()
        try:
            writer.close()
        except Exception as err:  # noqa: BLE001 - rosbags and sqlite3 raise several types
            raise self._fail(BagWriteError(self._split_file(), f'cannot close split {index}: '
                                           f'{error_reason(err)}')) from err
        self._writer = None  # closed: nothing to abort
        try:
            meta = yaml.load((folder / 'metadata.yaml').read_text(), Loader=_LOADER)  # noqa: S506 - safe
            meta = meta['rosbag2_bagfile_information']
            src = folder / meta['relative_file_paths'][0]
            entry = dict(meta['files'][0])
            counts = {t['topic_metadata']['name']: int(t['message_count'])
                      for t in meta['topics_with_message_count']}
        except Exception as err:  # noqa: BLE001 - OSError, YAML or a missing key
            raise self._fail(BagWriteError(folder / 'metadata.yaml', f'cannot read the '
                                           f'metadata of split {index}: {error_reason(err)}')) from err
        name = f'{self.path.name}_{index}{self.suffix}'
        try:
            os.replace(src, self.path / name)
        except OSError as err:
            raise self._fail(BagWriteError(self.path / name, f'cannot move split {index} '
                                           f'into the bag: {error_reason(err)}')) from err
        entry['path'] = name
        # The split's own topic metadata (offered QoS, type hash) goes into metadata.yaml from
        # the first split on: rosbags matches the mcap's channels to the metadata's topics by
        # it, and a bag of one split, listed with a bare stand-in, read as no messages at all.
        for t in meta['topics_with_message_count']:
            self._topic_metadata.setdefault(t['topic_metadata']['name'], t['topic_metadata'])
        try:
            self._write_metadata([*self._files, entry], [*self._file_counts, counts])
        except BagWriteError as err:
            # metadata.yaml is the one before (replaced atomically), which does not list the
            # file: it goes, so that the bag holds what its metadata says.
            try:
                _remove_tree(self.path / name)
                self.notes.append(f'removed {self.path / name} ({sum(counts.values())} '
                                  'messages lost): metadata.yaml could not list it')
            except BagWriteError as left:
                self.notes.append(f'{left}; metadata.yaml does not list it')
            self._split_counts = {}  # lost with the file: not pending any more
            raise self._fail(err) from err
        self._files.append(entry)
        self._file_counts.append(counts)
        self._split_counts = {}
        self._split_start_ns = None
        self._index += 1
        self.stats.files.append(name)
        try:
            _remove_tree(folder)
        except BagWriteError as err:
            raise self._fail(err) from err

    def _write_metadata(self, files: list[dict], file_counts: list[dict[str, int]]) -> None:
        """Write ``metadata.yaml`` listing ``files`` (atomically: a reader finds the one
        before or this one).

        Raises:
            BagWriteError: it could not be written (the one before stays).
        """
        start = min((f['starting_time']['nanoseconds_since_epoch'] for f in files), default=0)
        end = max((f['starting_time']['nanoseconds_since_epoch'] + f['duration']['nanoseconds']
                   for f in files), default=0)
        closed: dict[str, int] = {}
        for counts in file_counts:
            for topic, count in counts.items():
                closed[topic] = closed.get(topic, 0) + count
        topics = []  # the counts of the closed files only: what a reader will find
        for t in self._topics.values():
            meta = self._topic_metadata.get(t.name) or {
                'name': t.name, 'type': t.msgtype, 'serialization_format': 'cdr',
                'offered_qos_profiles': [], 'type_description_hash': ''}
            topics.append({'topic_metadata': meta, 'message_count': closed.get(t.name, 0)})
        info = {
            'version': 9,
            'storage_identifier': self.storage,
            'duration': {'nanoseconds': max(end - start, 0)},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': sum(f['message_count'] for f in files),
            'topics_with_message_count': topics,
            'compression_format': '',
            'compression_mode': '',
            'relative_file_paths': [f['path'] for f in files],
            'files': files,
            'custom_data': None,
            'ros_distro': 'jazzy',
        }
        tmp = self.path / '.metadata.yaml.tmp'
        try:
            tmp.write_text(yaml.dump({'rosbag2_bagfile_information': info}, Dumper=_DUMPER,
                                     sort_keys=False))
            os.replace(tmp, self.path / 'metadata.yaml')
        except OSError as err:
            failure = BagWriteError(self.path / 'metadata.yaml', f'cannot write it: '
                                    f'{error_reason(err)}')
            try:
                _remove_tree(tmp)
            except BagWriteError as left:
                self.notes.append(str(left))
            raise failure from err

    def flush(self) -> None:
        """Close the current split now (its messages become readable).

        Raises:
            BagWriteError: it could not be closed (the writer stops).
        """
        self._close_split()

    def maybe_split(self, now_ns: int) -> None:
        """Close the split if it is older than the split duration (call it periodically,
        so that a quiet topic does not keep a split open).

        Raises:
            BagWriteError: it could not be closed (the writer stops).
        """
        if self._writer is not None and self._split_start_ns is not None \
                and now_ns - self._split_start_ns >= self.split_ns:
            self.flush()

    def close(self) -> None:
        """Close the split being written, and remove the scratch folder; idempotent.

        After a failure, the bag is made to list only the files that are still there (the
        bag folder removed: none), so that its metadata counts what a reader finds.

        Raises:
            BagWriteError: the close itself failed (not raised again for a failure of before,
                which ``failure`` holds).
        """
        if self._closed:
            return
        self._closed = True
        failed_before = self.failure is not None
        try:
            if not failed_before:
                self.flush()
        except BagWriteError:
            pass  # self.failure: raised below, once the bag is settled
        self._abandon_split()  # nothing, unless a failure left a split
        if self.failure is not None:
            self._keep_what_is_there()
        try:
            _remove_tree(self._scratch)
        except BagWriteError as err:
            if self.failure is None:
                self.failure = err
            else:
                self.notes.append(str(err))
        if self.failure is not None and not failed_before:
            raise self.failure

    def _keep_what_is_there(self) -> None:
        """After a failure: the files listed that are gone are dropped from the counts (and
        from ``metadata.yaml`` when the folder is still there)."""
        if not self.path.is_dir():
            if self._files:
                self.notes.append(f'the bag folder {self.path} is gone: its {len(self._files)} '
                                  f'file(s), {self.recorded_messages} messages, are lost')
            self._files, self._file_counts = [], []
            return
        kept = [k for k, f in enumerate(self._files) if (self.path / f['path']).is_file()]
        if len(kept) == len(self._files):
            return
        gone = [self._files[k]['path'] for k in range(len(self._files)) if k not in kept]
        files = [self._files[k] for k in kept]
        counts = [self._file_counts[k] for k in kept]
        lost = self.recorded_messages - sum(sum(c.values()) for c in counts)
        self._files, self._file_counts = files, counts
        self.notes.append(f'{len(gone)} file(s) of the bag are gone ({", ".join(gone)[:200]}): '
                          f'{lost} messages lost')
        try:
            self._write_metadata(files, counts)
        except BagWriteError as err:
            self.notes.append(f'{err}: it still lists the files that are gone')

    def __enter__(self) -> SplitBagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class BagTopic:
    name: str
    msgtype: str
    count: int
    msgdef: str
    qos: str


class TopicSelection(NamedTuple):
    """Which topics of a bag are played, and which are left out and why (bag order)."""

    #: The topics played.
    played: tuple[str, ...]
    #: Left out because other topics were named.
    not_named: tuple[str, ...]
    #: Left out because they are played only when named, and none was named.
    held_back: tuple[str, ...]


def mcap_message_count(bag: Path) -> int:
    """The messages in a bag's mcap files, counted by the ``mcap`` library's own reader: a
    second reader beside rosbags, to check that every message ``metadata.yaml`` counts is in
    the files (the recorder's failure tests)."""
    import mcap.reader  # noqa: PLC0415 - the mcap library only where a count is asked for

    count = 0
    for f in sorted(Path(bag).glob('*.mcap')):
        with f.open('rb') as fh:
            count += sum(1 for _ in mcap.reader.make_reader(fh).iter_messages())
    return count


def select_topics(bag_topics: Sequence[str], named: Sequence[str] = (),
                  held_back: Collection[str] = ()) -> TopicSelection:
    """The topics of a bag to play.

    Args:
        bag_topics: every topic of the bag, in the bag's order.
        named: the topics asked for, played whatever they are; empty: every topic of the
            bag but the ``held_back`` ones.
        held_back: topics played only when ``named`` names them (a replay's command topics).

    Raises:
        BagError: ``named`` names a topic that is not in the bag.
    """
    unknown = set(named) - set(bag_topics)
    if unknown:
        raise BagError(f'no topic {sorted(unknown)} in the bag (it has {sorted(set(bag_topics))})')
    if named:
        return TopicSelection(tuple(t for t in bag_topics if t in named),
                              tuple(t for t in bag_topics if t not in named), ())
    return TopicSelection(tuple(t for t in bag_topics if t not in held_back), (),
                          tuple(t for t in bag_topics if t in held_back))


class BagSource:
    """The messages of a rosbag2 bag, for replay; see the module docstring.

    Args:
        path: the bag folder.
        topics: the topics to read; empty: every topic but the ``held_back`` ones.
        held_back: topics read only when ``topics`` names them (:func:`select_topics`).
    """

    def __init__(self, path: str | Path, topics: Sequence[str] = (), *,
                 held_back: Collection[str] = ()) -> None:
        self.path = Path(path)
        if not (self.path / 'metadata.yaml').is_file():
            raise BagError(f'{self.path}: not a rosbag2 bag (no metadata.yaml)')
        try:
            info = yaml.safe_load((self.path / 'metadata.yaml').read_text())
            info = info['rosbag2_bagfile_information']
            self.version = int(info['version'])
            files = [self.path / f for f in info['relative_file_paths']]
            with Reader(self.path) as reader:
                connections = list(reader.connections)
                self.start_ns, self.end_ns = reader.start_time, reader.end_time
                declared = reader.message_count
        except Exception as err:  # noqa: BLE001 - rosbags raises several unrelated types
            raise BagError(f'{self.path}: cannot open: {err}') from None
        try:
            self.selection = select_topics(list(dict.fromkeys(c.topic for c in connections)),
                                           topics, held_back)
        except BagError as err:
            raise BagError(f'{self.path}: {err}') from None
        self.connections = [c for c in connections if c.topic in self.selection.played]
        self.typestore = jazzy_typestore()
        self.topics: dict[str, BagTopic] = {}
        for c in self.connections:
            self._check_type(c)
            assert isinstance(c.ext, ConnectionExtRosbag2)  # a rosbag2 Reader's connections
            self.topics[c.topic] = BagTopic(c.topic, c.msgtype, c.msgcount, c.msgdef.data,
                                            str(c.ext.offered_qos_profiles))
        self._files = files
        self._declared = declared
        self._per_file = False
        if declared and self.connections and sum(c.msgcount for c in self.connections):
            if next(self._iterate(False), None) is None:
                self._per_file = True  # the v4 QoS quirk: read the storage files one by one
                if next(self._iterate(True), None) is None:
                    raise BagError(f'{self.path}: the metadata lists {declared} messages, but '
                                   'none could be read')
            # Old metadata may state a starting time after the first message: trust the data.
            first = next(self.messages(), None)
            if first is not None:
                self.start_ns = min(self.start_ns, first[0])

    def _check_type(self, c: Connection) -> None:
        """The type must be known (Jazzy) or defined by a parseable definition in the bag."""
        if '/msg/' not in c.msgtype and '/srv/' not in c.msgtype:
            raise BagError(f'topic {c.topic}: type name {c.msgtype!r} is not of the form '
                           'package/msg/Name (an old bag); cannot replay it')
        if c.msgtype in self.typestore.fielddefs:
            return
        definition = c.msgdef.data
        if not definition:
            raise BagError(f'topic {c.topic}: type {c.msgtype} is unknown here and the bag '
                           'carries no definition of it')
        try:
            types = get_types_from_msg(definition, c.msgtype)
            self.typestore.register(types)
        except Exception as err:  # noqa: BLE001 - the parser raises several types
            first = (str(err).strip().splitlines() or [type(err).__name__])[0][:160]
            raise BagError(f'topic {c.topic}: the definition of {c.msgtype} in the bag does '
                           f'not parse ({first})') from None

    def _iterate(self, per_file: bool) -> Iterator[tuple[int, str, str, bytes]]:
        names = {c.topic for c in self.connections}
        if not per_file:
            with Reader(self.path) as reader:
                conns = [c for c in reader.connections if c.topic in names]
                for conn, t_ns, raw in reader.messages(connections=conns):
                    yield t_ns, conn.topic, conn.msgtype, raw
            return
        # File by file, merged in time order (small bags: the old fixtures).
        rows = []
        for file in self._files:
            with Reader(file) as reader:
                conns = [c for c in reader.connections if c.topic in names]
                rows += [(t, c.topic, c.msgtype, raw) for c, t, raw in reader.messages(connections=conns)]
        rows.sort(key=lambda r: r[0])
        yield from rows

    def messages(self) -> Iterator[tuple[int, str, str, bytes]]:
        """(receive time ns, topic, type, raw CDR) in time order."""
        yield from self._iterate(self._per_file)

    def header_first(self, msgtype: str) -> bool:
        """Whether the type's first field is a std_msgs/Header (its stamp can be rewritten)."""
        fields = self.typestore.fielddefs[msgtype][1]
        if not fields:
            return False
        _, (kind, spec) = fields[0]
        return spec == 'std_msgs/msg/Header' or (isinstance(spec, tuple) and
                                                  spec[0] == 'std_msgs/msg/Header')


def restamp_cdr(raw: bytes, stamp_ns: int) -> bytes:
    """A CDR message whose first field is a std_msgs/Header, with the header's stamp replaced.

    Hand-written rather than deserialize → change → serialize: the stamp is always the first
    eight bytes after the four-byte encapsulation header (int32 sec, uint32 nanosec, in the
    byte order the encapsulation names), and patching them keeps every other byte as it was.
    """
    if len(raw) < 12:
        raise BagError(f'a {len(raw)}-byte message has no header stamp')
    order: Literal['little', 'big'] = 'little' if raw[1] & 1 else 'big'
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return raw[:4] + sec.to_bytes(4, order, signed=True) + nsec.to_bytes(4, order) + raw[12:]


def read_stamp_ns(raw: bytes) -> int:
    """The header stamp of such a message, ns."""
    order: Literal['little', 'big'] = 'little' if raw[1] & 1 else 'big'
    return int.from_bytes(raw[4:8], order, signed=True) * 1_000_000_000 + \
        int.from_bytes(raw[8:12], order)


_T = TypeVar('_T')
#: What read_ahead's thread hands over after the last item.
_END = object()


@dataclass(frozen=True)
class _Failure:
    """What read_ahead's thread hands over when ``items`` failed: raised by the consumer."""

    error: BaseException


def read_ahead(items: Iterable[_T], depth: int = 2000) -> Generator[_T, None, None]:
    """``items`` in order, read by a thread of their own at most ``depth`` items ahead.

    A failure of ``items`` is raised here, where the consumer takes the item that would
    have come next. Ending the iteration early (``close``, or the generator collected) stops
    the thread. The thread is started by the first ``next`` and inherits the scheduling
    policy of the consumer's thread, which starts it.

    Raises:
        ValueError: ``depth`` < 1.
    """
    if depth < 1:
        raise ValueError(f'read_ahead needs depth >= 1, got {depth}')
    return _read_ahead(items, depth)


def _read_ahead(items: Iterable[_T], depth: int) -> Generator[_T, None, None]:
    handed: queue.Queue[Any] = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def hand(item: object) -> bool:
        """Put ``item``, waiting while the queue is full; False once the consumer stopped."""
        while not stop.is_set():
            try:
                handed.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def read() -> None:
        try:
            for item in items:
                if not hand(item):
                    return
        except BaseException as err:  # noqa: BLE001 - handed over, raised by the consumer
            hand(_Failure(err))
            return
        hand(_END)

    reader = threading.Thread(target=read, name='bag-read-ahead', daemon=True)
    reader.start()
    try:
        while (item := handed.get()) is not _END:
            if isinstance(item, _Failure):
                raise item.error
            yield item
    finally:
        stop.set()
        reader.join(timeout=1.0)
