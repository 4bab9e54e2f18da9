"""H.264 in MP4 with a variable frame rate and dropped frames, decoded by
VideoFile with the container's timestamps.

This OpenCV build has H.264 and HEVC decoders but no encoder for either (see
the probe in test_sources_video.py), so the test writes its own H.264: every
macroblock I_PCM (raw samples, ITU-T H.264 sections 7.3.2.1, 7.3.2.2, 7.3.3,
7.3.5), all frames IDR, muxed into a minimal ISO BMFF file (ISO/IEC 14496-12
and -15) whose ``stts`` gives each frame its own duration. Decoded frames are
then the YUV 4:2:0 samples written, converted back to BGR.
"""

from __future__ import annotations

import re
import struct

import cv2
import numpy as np
import pytest

from visform.io.sources import VideoFile


class Bits:
    """An MSB-first bit writer with Exp-Golomb codes."""

    def __init__(self):
        self.bits: list[int] = []

    def u(self, n: int, value: int) -> None:
        self.bits += [(value >> (n - 1 - i)) & 1 for i in range(n)]

    def ue(self, value: int) -> None:
        code = value + 1
        self.u(2 * code.bit_length() - 1, code)

    def se(self, value: int) -> None:
        self.ue(2 * value - 1 if value > 0 else -2 * value)

    def align_zero(self) -> None:
        self.bits += [0] * (-len(self.bits) % 8)

    def trailing(self) -> None:
        self.bits.append(1)
        self.align_zero()

    def bytes(self) -> bytes:
        assert len(self.bits) % 8 == 0
        return np.packbits(np.array(self.bits, np.uint8)).tobytes()


def nal(header: int, rbsp: bytes) -> bytes:
    """A NAL unit: header byte and the RBSP with emulation prevention (7.4.1)."""
    return bytes([header]) + re.sub(rb"\x00\x00(?=[\x00-\x03])", b"\x00\x00\x03", rbsp)


def sps(width: int, height: int) -> bytes:
    b = Bits()
    b.u(8, 66)          # profile_idc: Baseline
    b.u(8, 0)           # constraint flags
    b.u(8, 30)          # level_idc 3.0
    b.ue(0)             # seq_parameter_set_id
    b.ue(0)             # log2_max_frame_num_minus4
    b.ue(2)             # pic_order_cnt_type 2: output order = decoding order
    b.ue(1)             # max_num_ref_frames
    b.u(1, 0)           # gaps_in_frame_num_value_allowed_flag
    b.ue(width // 16 - 1)
    b.ue(height // 16 - 1)
    b.u(1, 1)           # frame_mbs_only_flag
    b.u(1, 0)           # direct_8x8_inference_flag
    b.u(1, 0)           # frame_cropping_flag
    b.u(1, 0)           # vui_parameters_present_flag
    b.trailing()
    return nal(0x67, b.bytes())


def pps() -> bytes:
    b = Bits()
    b.ue(0)             # pic_parameter_set_id
    b.ue(0)             # seq_parameter_set_id
    b.u(1, 0)           # entropy_coding_mode_flag: CAVLC
    b.u(1, 0)           # bottom_field_pic_order_in_frame_present_flag
    b.ue(0)             # num_slice_groups_minus1
    b.ue(0)             # num_ref_idx_l0_default_active_minus1
    b.ue(0)             # num_ref_idx_l1_default_active_minus1
    b.u(1, 0)           # weighted_pred_flag
    b.u(2, 0)           # weighted_bipred_idc
    b.se(0)             # pic_init_qp_minus26
    b.se(0)             # pic_init_qs_minus26
    b.se(0)             # chroma_qp_index_offset
    b.u(1, 0)           # deblocking_filter_control_present_flag
    b.u(1, 0)           # constrained_intra_pred_flag
    b.u(1, 0)           # redundant_pic_cnt_present_flag
    b.trailing()
    return nal(0x68, b.bytes())


def idr_slice(bgr: np.ndarray, idr_id: int) -> bytes:
    """One IDR picture of I_PCM macroblocks holding the frame's YUV 4:2:0 samples."""
    h, w = bgr.shape[:2]
    yuv = cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420)
    yuv = np.maximum(yuv, 1)   # no zero samples: no emulation prevention inside them
    y = yuv[:h]
    u = yuv[h:h + h // 4].reshape(h // 2, w // 2)
    v = yuv[h + h // 4:].reshape(h // 2, w // 2)
    b = Bits()
    b.ue(0)             # first_mb_in_slice
    b.ue(7)             # slice_type: I (all slices)
    b.ue(0)             # pic_parameter_set_id
    b.u(4, 0)           # frame_num
    b.ue(idr_id)        # idr_pic_id (differs between consecutive IDRs)
    b.u(1, 0)           # no_output_of_prior_pics_flag
    b.u(1, 0)           # long_term_reference_flag
    b.se(0)             # slice_qp_delta
    out = bytearray()
    for my in range(h // 16):
        for mx in range(w // 16):
            b.ue(25)    # mb_type I_PCM, then pcm_alignment_zero_bits and the samples
            b.align_zero()
            out += b.bytes()
            b = Bits()
            out += y[16 * my:16 * my + 16, 16 * mx:16 * mx + 16].tobytes()
            out += u[8 * my:8 * my + 8, 8 * mx:8 * mx + 8].tobytes()
            out += v[8 * my:8 * my + 8, 8 * mx:8 * mx + 8].tobytes()
    b.trailing()
    out += b.bytes()
    return nal(0x65, bytes(out))


def box(kind: bytes, *payload: bytes) -> bytes:
    body = b"".join(payload)
    return struct.pack(">I", 8 + len(body)) + kind + body


def full(kind: bytes, version: int, flags: int, *payload: bytes) -> bytes:
    return box(kind, struct.pack(">I", (version << 24) | flags), *payload)


UNITY = struct.pack(">9I", 0x10000, 0, 0, 0, 0x10000, 0, 0, 0, 0x40000000)


def write_h264_mp4(path, frames, durations, timescale: int = 1000) -> None:
    """An MP4 of I_PCM H.264 frames, frame k lasting `durations[k]` ticks of `timescale`."""
    h, w = frames[0].shape[:2]
    s, p = sps(w, h), pps()
    samples = []
    for k, f in enumerate(frames):
        n = idr_slice(f, k % 2)
        samples.append(struct.pack(">I", len(n)) + n)
    ftyp = box(b"ftyp", b"isom", struct.pack(">I", 512), b"isomiso2avc1mp41")
    mdat = box(b"mdat", *samples)
    total = int(sum(durations))
    avcc = box(b"avcC", bytes([1, s[1], s[2], s[3], 0xFF, 0xE1]), struct.pack(">H", len(s)), s,
               bytes([1]), struct.pack(">H", len(p)), p)
    avc1 = box(b"avc1", bytes(6), struct.pack(">HHH", 1, 0, 0), bytes(12), struct.pack(">HH", w, h),
               struct.pack(">II", 0x480000, 0x480000), bytes(4), struct.pack(">H", 1), bytes(32),
               struct.pack(">Hh", 0x18, -1), avcc)
    runs = []
    for d in durations:
        if runs and runs[-1][1] == d:
            runs[-1][0] += 1
        else:
            runs.append([1, int(d)])
    stbl = box(b"stbl",
               full(b"stsd", 0, 0, struct.pack(">I", 1), avc1),
               full(b"stts", 0, 0, struct.pack(">I", len(runs)), *(struct.pack(">II", *r) for r in runs)),
               full(b"stsc", 0, 0, struct.pack(">IIII", 1, 1, len(samples), 1)),
               full(b"stsz", 0, 0, struct.pack(">II", 0, len(samples)),
                    *(struct.pack(">I", len(x)) for x in samples)),
               full(b"stco", 0, 0, struct.pack(">II", 1, len(ftyp) + 8)))
    minf = box(b"minf", full(b"vmhd", 0, 1, bytes(8)),
               box(b"dinf", full(b"dref", 0, 0, struct.pack(">I", 1), full(b"url ", 0, 1))), stbl)
    mdia = box(b"mdia",
               full(b"mdhd", 0, 0, struct.pack(">IIII", 0, 0, timescale, total), struct.pack(">HH", 0x55C4, 0)),
               full(b"hdlr", 0, 0, bytes(4), b"vide", bytes(12), b"VideoHandler\x00"), minf)
    movie_total = total * 1000 // timescale
    tkhd = full(b"tkhd", 0, 3, struct.pack(">IIIII", 0, 0, 1, 0, movie_total), bytes(8),
                struct.pack(">hhhH", 0, 0, 0, 0), UNITY, struct.pack(">II", w << 16, h << 16))
    mvhd = full(b"mvhd", 0, 0, struct.pack(">IIIIIH", 0, 0, 1000, movie_total, 0x10000, 0x100), bytes(10),
                UNITY, bytes(24), struct.pack(">I", 2))
    moov = box(b"moov", mvhd, box(b"trak", tkhd, mdia))
    path.write_bytes(ftyp + mdat + moov)


def _frames(n: int, size=(64, 48)) -> list[np.ndarray]:
    rng = np.random.default_rng(6)
    out = []
    for k in range(n):
        f = np.full((size[1], size[0], 3), (150, 150, 145), np.uint8)
        cv2.rectangle(f, (4 + 3 * k, 10), (20 + 3 * k, 30), (40, 40, 220), -1)
        out.append(np.clip(f + rng.normal(0, 4, f.shape), 0, 255).astype(np.uint8))
    return out


def test_h264_mp4_decodes_with_variable_durations_and_a_gap(tmp_path):
    # Frame durations in ms (timescale 1000): 33 then 50 ms, a gap of 200 ms
    # (frames dropped by the camera), then 20 ms. Expected times are their
    # cumulative sums: the container's timestamps, exactly (to the 1 ms tick).
    durations = [33, 33, 33, 50, 50, 200, 20, 20, 20, 33]
    frames = _frames(len(durations))
    path = tmp_path / "vfr.mp4"
    write_h264_mp4(path, frames, durations)
    src = VideoFile.open(path)
    assert src.codec == "h264" and src.size == (64, 48) and src.frames == len(frames)
    got = list(src)
    assert [k for k, _, _ in got] == list(range(len(frames)))
    expected = np.concatenate([[0], np.cumsum(durations)[:-1]]) / 1000.0
    np.testing.assert_allclose([t for _, t, _ in got], expected, atol=1e-6)
    # I_PCM is lossless in YUV 4:2:0: decoded BGR differs from the source only
    # by the colour conversion and chroma subsampling (bound measured: a few
    # levels on this smooth content; 8 allows for the noise edges).
    for (_, _, f), ref in zip(got, frames):
        ref420 = cv2.cvtColor(cv2.cvtColor(ref, cv2.COLOR_BGR2YUV_I420), cv2.COLOR_YUV2BGR_I420)
        assert np.abs(f.astype(int) - ref420.astype(int)).mean() < 2.0
        assert np.abs(f.astype(int) - ref.astype(int)).mean() < 8.0


def test_h264_mp4_cut_before_its_index_is_a_clear_error(tmp_path):
    # moov after mdat: cutting the file loses the index, so nothing can be
    # decoded and the open fails with a clear message (not a traceback).
    frames = _frames(12)
    path = tmp_path / "cut.mp4"
    write_h264_mp4(path, frames, [33] * 12)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    from visform.common.errors import InputError
    with pytest.raises(InputError, match="cut short|damaged"):
        VideoFile.open(path)
