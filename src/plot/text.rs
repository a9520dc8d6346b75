//! Text drawn a glyph at a time. plotters 0.3.7's ab_glyph backend starts
//! each glyph's pixels at the pen, dropping the glyph's own offset from it
//! (its outline's `px_bounds().min.x`, the left side bearing), so letters
//! drift by their bearings and words split or run together ("time since
//! r elease", "GNLTP"; plotters issue #576). Drawing each glyph as its own
//! one-letter text at the pen plus that offset puts it where the font
//! says; the font is the one registered for plotters.

use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, ScaleFont};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontTransform;

use super::FONT;

fn font() -> Option<&'static FontRef<'static>> {
    static PARSED: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    PARSED
        .get_or_init(|| FontRef::try_from_slice(epaint_default_fonts::UBUNTU_LIGHT).ok())
        .as_ref()
}

/// Where each glyph of `text` starts along the line at `size` px, and the
/// line's length.
fn layout(text: &str, size: f64) -> (Vec<(i32, char)>, i32) {
    let Some(font) = font() else {
        // Unreachable with the bundled font; an even spacing still reads.
        let step = (0.55 * size) as i32;
        let glyphs = text.chars().zip(0..).map(|(c, k)| (k * step, c)).collect();
        return (glyphs, step * text.chars().count() as i32);
    };
    let scaled = font.as_scaled(size as f32);
    let (mut pen, mut previous, mut glyphs) = (0f32, None, Vec::new());
    for c in text.chars() {
        let id = scaled.glyph_id(c);
        if let Some(p) = previous {
            pen += scaled.kern(p, id);
        }
        if let Some(outline) = scaled.outline_glyph(scaled.scaled_glyph(c)) {
            glyphs.push(((pen + outline.px_bounds().min.x).round() as i32, c));
        }
        pen += scaled.h_advance(id);
        previous = Some(id);
    }
    (glyphs, pen.round() as i32)
}

/// The length of `text` at `size` px.
pub fn text_width(text: &str, size: f64) -> i32 {
    layout(text, size).1
}

/// Draws `text` with its start at `at` (the top left of a horizontal line;
/// the bottom left of a vertical one, which reads upwards).
pub fn draw_text<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    text: &str,
    at: (i32, i32),
    size: f64,
    vertical: bool,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let mut style = (FONT, size).into_font();
    if vertical {
        style = style.transform(FontTransform::Rotate270);
    }
    for (offset, c) in layout(text, size).0 {
        let position = if vertical {
            (at.0, at.1 - offset)
        } else {
            (at.0 + offset, at.1)
        };
        area.draw(&Text::new(c.to_string(), position, style.clone()))?;
    }
    Ok(())
}

/// Draws `text` centred on `x`, its top at `y`.
pub fn draw_centred<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    text: &str,
    (x, y): (i32, i32),
    size: f64,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    draw_text(area, text, (x - text_width(text, size) / 2, y), size, false)
}

/// Draws a title centred on `x` within `width` px, its top at `y`, in at
/// most `room` px of height: at `size` if it fits, else smaller, else on
/// two lines split at the space nearest its middle (a log's path makes
/// titles long).
pub fn draw_title<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    text: &str,
    (x, y, width): (i32, i32, i32),
    (size, room): (f64, i32),
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let usable = width - 24;
    let smallest = 14.0;
    let fitting = |line: &str| {
        let mut s = size;
        while s > smallest && text_width(line, s) > usable {
            s -= 1.0;
        }
        s
    };
    let one = fitting(text);
    if text_width(text, one) <= usable {
        return draw_centred(area, text, (x, y), one);
    }
    let middle = text.len() / 2;
    let split = text
        .char_indices()
        .filter(|&(_, c)| c == ' ')
        .map(|(i, _)| i)
        .min_by_key(|&i| i.abs_diff(middle));
    let Some(split) = split else {
        return draw_centred(area, text, (x, y), one);
    };
    let (first, second) = (&text[..split], text[split + 1..].trim_start());
    let two = fitting(first)
        .min(fitting(second))
        .min(f64::from(room) / 2.7);
    let gap = (two * 1.15).round() as i32;
    let top = y.min(8);
    draw_centred(area, first, (x, top), two)?;
    draw_centred(area, second, (x, top + gap), two)
}
