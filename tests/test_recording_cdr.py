"""The recorder's own packing of messages and MCAP records gives the bytes of rosbags and mcap's Writer."""
import json

import zlib

import numpy as np
from mcap.writer import CompressionType, Writer

from perception import contract as C
from sim.recording import (T0_NS, CloudMsg, DigEventMsg, ImageMsg, JointStateMsg, PressureMsg,
                           RecordingWriter, TfMsg, typestore)


def reference(path, metadata, msgs):
    """The same messages through rosbags message objects and mcap's Writer (the recorder as it was)."""
    ts = typestore()
    T = ts.types
    fh = open(path, "wb")
    w = Writer(fh, use_chunking=False, compression=CompressionType.NONE)
    w.start(profile="ros2", library="excavation-twin")
    w.add_metadata(C.METADATA, {k: json.dumps(v) for k, v in metadata.items()})
    schemas, channels = {}, {}

    def header(t, frame):
        ns = T0_NS + int(round(t * 1e9))
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9),
                                        frame_id=frame)

    def write(topic, msgtype, t, msg):
        if topic not in channels:
            if msgtype not in schemas:
                schemas[msgtype] = w.register_schema(msgtype, "ros2msg", ts.generate_msgdef(msgtype, ros_version=2)[0].encode())
            channels[topic] = w.register_channel(topic, "cdr", schemas[msgtype])
        ns = T0_NS + int(round(t * 1e9))
        w.add_message(channels[topic], ns, bytes(ts.serialize_cdr(msg, msgtype)), ns, write.seq)
        write.seq += 1
    write.seq = 0

    for m in msgs:
        if isinstance(m, JointStateMsg):
            write(C.JOINT_STATES, "sensor_msgs/msg/JointState", m.t, T["sensor_msgs/msg/JointState"](
                header=header(m.t, "house"), name=list(C.JOINT_NAMES), position=np.asarray(m.position, np.float64),
                velocity=np.zeros(0), effort=np.zeros(0)))
        elif isinstance(m, PressureMsg):
            write(C.pressure_topic(m.cylinder, m.chamber), "sensor_msgs/msg/FluidPressure", m.t,
                  T["sensor_msgs/msg/FluidPressure"](header=header(m.t, C.cylinder_frame(m.cylinder)),
                                                     fluid_pressure=float(m.pa), variance=float(m.variance)))
        elif isinstance(m, TfMsg):
            tfs = [T["geometry_msgs/msg/TransformStamped"](
                header=header(m.t, parent), child_frame_id=child, transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]),
                                                               w=float(q[0]))))
                for parent, child, p, q in m.transforms]
            write(C.TF_STATIC if m.static else C.TF, "tf2_msgs/msg/TFMessage", m.t,
                  T["tf2_msgs/msg/TFMessage"](transforms=tfs))
        elif isinstance(m, CloudMsg):
            fields = [T["sensor_msgs/msg/PointField"](name=k, offset=4 * i, datatype=7, count=1)
                      for i, k in enumerate(("x", "y", "z"))]
            cols = [np.asarray(m.xyz, np.float32)]
            if m.rgb is not None:
                fields.append(T["sensor_msgs/msg/PointField"](name="rgb", offset=12, datatype=7, count=1))
                c = np.asarray(m.rgb, np.uint32)
                cols.append(((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype(np.uint32).view(np.float32)[:, None])
            arr = np.ascontiguousarray(np.hstack(cols), dtype=np.float32)
            step = 4 * arr.shape[1]
            write(m.topic, "sensor_msgs/msg/PointCloud2", m.t, T["sensor_msgs/msg/PointCloud2"](
                header=header(m.t, m.frame), height=1, width=len(m.xyz), fields=fields, is_bigendian=False,
                point_step=step, row_step=step * len(m.xyz), data=arr.view(np.uint8).ravel(), is_dense=True))
        elif isinstance(m, ImageMsg):
            h, wd = m.img.shape[:2]
            write(m.topic, "sensor_msgs/msg/Image", m.t, T["sensor_msgs/msg/Image"](
                header=header(m.t, m.frame), height=h, width=wd, encoding="rgb8", is_bigendian=0, step=3 * wd,
                data=np.ascontiguousarray(m.img, np.uint8).ravel()))
        elif isinstance(m, DigEventMsg):
            write(C.DIG_EVENTS, C.DIG_EVENT_TYPE, m.t, T[C.DIG_EVENT_TYPE](header=header(m.t, C.WORLD),
                                                                           index=m.index, phase=m.phase))
    w.finish()
    fh.close()


def messages(rng):
    out = [TfMsg(0.0, [("world", "stereo_optical", np.array([1.0, -2.0, 3.0]), np.array([0.5, 0.5, -0.5, 0.5])),
                       ("world", "l", np.array([0, 0, 1]), np.array([1.0, 0, 0, 0]))], static=True),
           DigEventMsg(0.0, 0, "reference")]
    for k in range(40):
        t = 0.01 * k + rng.uniform(0, 1e-3)
        out.append(JointStateMsg(t, rng.normal(size=4)))
        for c in C.CYLINDERS:
            for s in C.CHAMBERS:
                out.append(PressureMsg(t, c, s, float(rng.uniform(0, 2e7)), 1e10))
        if k % 2:
            out.append(TfMsg(t, [(p, c, rng.normal(size=3), rng.normal(size=4))
                                 for p, c in zip(("world",) + C.LINKS[:-1], C.LINKS)]))
        if k % 13 == 0:
            n = int(rng.integers(0, 50))
            out.append(CloudMsg(t, C.STEREO_POINTS, C.STEREO_FRAME, rng.normal(size=(n, 3)).astype(np.float32),
                                rng.integers(0, 256, (n, 3), dtype=np.uint8) if k % 2 == 0 else None))
            out.append(ImageMsg(t, C.STEREO_IMAGE, C.STEREO_FRAME, rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)))
    out.append(DigEventMsg(out[-1].t, 1, "capture"))
    return out


def test_recorder_bytes_equal_rosbags_and_mcap_writer(tmp_path):
    rng = np.random.default_rng(4)
    msgs = messages(rng)
    meta = {"scenario": "x", "seed": 3, "dig_region": [[0, 1], [2, 3]]}
    reference(tmp_path / "ref.mcap", meta, msgs)
    w = RecordingWriter(tmp_path / "mine.mcap", meta)
    for k, m in enumerate(msgs):
        w.write_message(m)
        if k % 7 == 0:
            w.flush()
    w.close()
    mine, ref = (tmp_path / "mine.mcap").read_bytes(), (tmp_path / "ref.mcap").read_bytes()
    # the same records byte for byte, except that ours fills in the data section's CRC (mcap's Writer
    # leaves it 0, "not computed"): DataEnd is opcode 0x0F with a 4-byte CRC
    end = ref.rindex(bytes([0x0F]) + (4).to_bytes(8, "little") + bytes(4))
    assert len(mine) == len(ref) and mine[:end] == ref[:end] and mine[end + 13:] == ref[end + 13:]
    assert int.from_bytes(mine[end + 9:end + 13], "little") == zlib.crc32(mine[:end])
