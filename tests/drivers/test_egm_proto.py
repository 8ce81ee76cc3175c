"""The EGM messages are protoc's output for drivers/abb/egm.proto, not hand-written.

grpcio-tools (protoc) is a test dependency: without it this file fails to import, it does not skip.
"""

import grpc_tools  # noqa: F401 - the compiler gen_egm runs

from drivers.abb import egm_pb2, gen_egm


def test_checked_in_module_is_what_protoc_generates_from_the_proto(tmp_path):
    assert gen_egm.generate(tmp_path).read_bytes() == gen_egm.GENERATED.read_bytes()


def test_required_fields_and_wire_layout_follow_the_proto():
    m = egm_pb2.EgmRobot()
    m.header.seqno = 7
    m.feedBack.cartesian.pos.x = 1.0
    assert not m.IsInitialized()  # y, z of EgmCartesian are required (proto2)
    m.feedBack.cartesian.pos.y = 2.0
    m.feedBack.cartesian.pos.z = 3.0
    back = egm_pb2.EgmRobot.FromString(m.SerializeToString())
    assert back.header.seqno == 7 and back.feedBack.cartesian.pos.z == 3.0
    # EgmMeasuredForce.force is field 2 in this (abb-robot-client) file, 1 in ABB's V1.1 file.
    assert egm_pb2.EgmMeasuredForce.DESCRIPTOR.fields_by_name["force"].number == 2
