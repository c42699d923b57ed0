"""``pointgrasp board``: a printable ChArUco board, true to scale, as PNG or PDF."""

from __future__ import annotations

import argparse
import struct
import zlib
from pathlib import Path

from pointgrasp.cli import options
from pointgrasp.errors import UsageError

NAME = "board"
HELP = "write a printable ChArUco board (PNG or PDF) for calibrate-camera"
DESCRIPTION = """Render the ChArUco board of calibrate-camera's --charuco options at --dpi,
with a white margin and a caption line giving its parameters. The PDF's page is the
board and its margin, true to scale; the PNG records its resolution. Print at 100 %
(no fit to page) and measure a square: it must be --square."""

METRES_PER_INCH = 0.0254
POINTS_PER_INCH = 72.0
MAX_SIDE_PX = 30000              # beyond it the image is far too big to be useful
MIN_PX_PER_BIT = 3               # a marker's cell this small prints, and detects, poorly


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``board``; :func:`run` runs it."""
    parser.add_argument("--charuco", required=True, metavar="COLSxROWS", help="squares")
    parser.add_argument("--square", type=options.positive_float, required=True, metavar="M",
                        help="side of a square, m")
    parser.add_argument("--marker", type=options.positive_float, required=True, metavar="M",
                        help="side of a marker, m")
    parser.add_argument("--dictionary", required=True, metavar="NAME",
                        help="OpenCV ArUco dictionary, e.g. DICT_6X6_250")
    parser.add_argument("--out", required=True, metavar="FILE", help="board.png or board.pdf")
    parser.add_argument("--dpi", type=options.positive_int, default=300,
                        help="print resolution, dots per inch (default 300)")
    parser.add_argument("--margin", type=options.positive_float, default=0.015, metavar="M",
                        help="white margin around the board, m (default 0.015)")


def run(args: argparse.Namespace) -> int:
    """Write the board; exit 2 (one line) on bad options."""
    from drivers.files import write_atomically

    out = Path(args.out)
    kind = out.suffix.lower()
    if kind not in (".png", ".pdf"):
        raise UsageError(f"--out {out}: the board is written as .png or .pdf")
    from pointgrasp.cli.calibrate_camera import board_spec

    spec = board_spec(args)
    image, px_per_metre = board_page(spec, args.dpi, args.margin)
    data = (pdf_document(image, px_per_metre) if kind == ".pdf"
            else png_document(image, px_per_metre))
    write_atomically(out, data)
    height, width = image.shape
    print(f"wrote {out}: {spec.describe()}, {1000 * width / px_per_metre:.1f} x "
          f"{1000 * height / px_per_metre:.1f} mm at {args.dpi} dpi; print at 100 %")
    return options.EXIT_OK


def board_page(spec, dpi: int, margin: float):
    """The board with its margin and caption, grey uint8 (H, W), and its scale (px/m).

    A square is a whole number of pixels (the nearest to ``dpi``); the scale returned
    is that of the image, so that a page sized from it is true to scale.
    """
    import cv2
    import numpy as np

    from calibration.lens import aruco_dictionary, render_board

    square_px = round(spec.square / METRES_PER_INCH * dpi)
    bits = aruco_dictionary(spec.dictionary).markerSize + 2
    if spec.marker / spec.square * square_px < MIN_PX_PER_BIT * bits:
        raise UsageError(f"--dpi {dpi} is too low for {1000 * spec.marker:g} mm markers of "
                         f"{bits} cells")
    px_per_metre = square_px / spec.square
    margin_px = round(margin * px_per_metre)
    caption_px = max(round(0.006 * px_per_metre), 12)     # a 6 mm caption band
    height = spec.rows * square_px + 2 * margin_px + caption_px
    width = spec.cols * square_px + 2 * margin_px
    if max(width, height) > MAX_SIDE_PX:
        raise UsageError(f"the board would be {width}x{height} px: lower --dpi")
    page = np.full((height, width), 255, np.uint8)
    page[margin_px:margin_px + spec.rows * square_px,
         margin_px:margin_px + spec.cols * square_px] = render_board(spec, square_px)
    caption = f"{spec.describe()} | {dpi} dpi, print at 100 % | pointgrasp board"
    font, thickness = cv2.FONT_HERSHEY_SIMPLEX, max(1, caption_px // 20)
    (text_w, text_h), _ = cv2.getTextSize(caption, font, 1.0, thickness)
    scale = min(0.6 * caption_px / text_h, (width - 2 * margin_px) / text_w)
    baseline_y = height - margin_px + round(0.5 * caption_px)
    cv2.putText(page, caption, (margin_px, baseline_y), font, scale, 0, thickness,
                cv2.LINE_AA)
    return page, px_per_metre


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return (struct.pack(">I", len(body)) + kind + body
            + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF))


def png_document(image, px_per_metre: float) -> bytes:
    """The grey image as PNG bytes with a ``pHYs`` chunk giving its scale (px/m)."""
    import cv2

    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise UsageError("the board could not be encoded as PNG")
    data = encoded.tobytes()
    ppm = round(px_per_metre)
    physical = _png_chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1))   # 1: per metre
    header_end = 8 + 25                  # signature, then IHDR (13 bytes + 12 of framing)
    return data[:header_end] + physical + data[header_end:]


def pdf_document(image, px_per_metre: float) -> bytes:
    """A one-page PDF whose page is the grey image (H, W) at ``px_per_metre``."""
    height, width = image.shape
    page_w = width / px_per_metre / METRES_PER_INCH * POINTS_PER_INCH
    page_h = height / px_per_metre / METRES_PER_INCH * POINTS_PER_INCH
    pixels = zlib.compress(image.tobytes(), 9)
    content = f"q {page_w:.4f} 0 0 {page_h:.4f} 0 0 cm /Im0 Do Q".encode()
    objects = [
        b"<< /Type /Catalog /Pages 2 0 R >>",
        b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
        (f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {page_w:.4f} {page_h:.4f}] "
         f"/Resources << /XObject << /Im0 5 0 R >> >> /Contents 4 0 R >>").encode(),
        b"<< /Length %d >>\nstream\n" % len(content) + content + b"\nendstream",
        (f"<< /Type /XObject /Subtype /Image /Width {width} /Height {height} "
         f"/ColorSpace /DeviceGray /BitsPerComponent 8 /Filter /FlateDecode "
         f"/Length {len(pixels)} >>\nstream\n").encode() + pixels + b"\nendstream",
    ]
    document = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
    offsets = []
    for number, body in enumerate(objects, start=1):
        offsets.append(len(document))
        document += b"%d 0 obj\n" % number + body + b"\nendobj\n"
    xref = len(document)
    document += b"xref\n0 %d\n0000000000 65535 f \n" % (len(objects) + 1)
    document += b"".join(b"%010d 00000 n \n" % offset for offset in offsets)
    document += (b"trailer\n<< /Size %d /Root 1 0 R >>\nstartxref\n%d\n%%%%EOF\n"
                 % (len(objects) + 1, xref))
    return bytes(document)
