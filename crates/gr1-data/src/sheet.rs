//! PNG contact sheets: rows of frames with a caption, for `gr1 data inspect` and the training
//! and demo reports. Captions use a built-in 5 x 7 pixel font (upper-case letters, digits and
//! common punctuation; lower-case text is drawn in capitals).

use gr1_preprocess::Image;

const GLYPHS: &[(char, [u8; 7])] = &[
    ('A', [0x0e, 0x11, 0x11, 0x1f, 0x11, 0x11, 0x11]),
    ('B', [0x1e, 0x11, 0x11, 0x1e, 0x11, 0x11, 0x1e]),
    ('C', [0x0e, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0e]),
    ('D', [0x1e, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1e]),
    ('E', [0x1f, 0x10, 0x10, 0x1e, 0x10, 0x10, 0x1f]),
    ('F', [0x1f, 0x10, 0x10, 0x1e, 0x10, 0x10, 0x10]),
    ('G', [0x0e, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0f]),
    ('H', [0x11, 0x11, 0x11, 0x1f, 0x11, 0x11, 0x11]),
    ('I', [0x0e, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0e]),
    ('J', [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0c]),
    ('K', [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11]),
    ('L', [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1f]),
    ('M', [0x11, 0x1b, 0x15, 0x15, 0x11, 0x11, 0x11]),
    ('N', [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11]),
    ('O', [0x0e, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0e]),
    ('P', [0x1e, 0x11, 0x11, 0x1e, 0x10, 0x10, 0x10]),
    ('Q', [0x0e, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0d]),
    ('R', [0x1e, 0x11, 0x11, 0x1e, 0x14, 0x12, 0x11]),
    ('S', [0x0f, 0x10, 0x10, 0x0e, 0x01, 0x01, 0x1e]),
    ('T', [0x1f, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04]),
    ('U', [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0e]),
    ('V', [0x11, 0x11, 0x11, 0x11, 0x11, 0x0a, 0x04]),
    ('W', [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0a]),
    ('X', [0x11, 0x11, 0x0a, 0x04, 0x0a, 0x11, 0x11]),
    ('Y', [0x11, 0x11, 0x11, 0x0a, 0x04, 0x04, 0x04]),
    ('Z', [0x1f, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1f]),
    ('0', [0x0e, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0e]),
    ('1', [0x04, 0x0c, 0x04, 0x04, 0x04, 0x04, 0x0e]),
    ('2', [0x0e, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1f]),
    ('3', [0x1f, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0e]),
    ('4', [0x02, 0x06, 0x0a, 0x12, 0x1f, 0x02, 0x02]),
    ('5', [0x1f, 0x10, 0x1e, 0x01, 0x01, 0x11, 0x0e]),
    ('6', [0x06, 0x08, 0x10, 0x1e, 0x11, 0x11, 0x0e]),
    ('7', [0x1f, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08]),
    ('8', [0x0e, 0x11, 0x11, 0x0e, 0x11, 0x11, 0x0e]),
    ('9', [0x0e, 0x11, 0x11, 0x0f, 0x01, 0x02, 0x0c]),
    ('.', [0, 0, 0, 0, 0, 0x0c, 0x0c]),
    (',', [0, 0, 0, 0, 0x0c, 0x04, 0x08]),
    (':', [0, 0x0c, 0x0c, 0, 0x0c, 0x0c, 0]),
    ('-', [0, 0, 0, 0x1f, 0, 0, 0]),
    ('_', [0, 0, 0, 0, 0, 0, 0x1f]),
    ('/', [0x01, 0x01, 0x02, 0x04, 0x08, 0x10, 0x10]),
    ('\'', [0x04, 0x04, 0x08, 0, 0, 0, 0]),
    ('(', [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02]),
    (')', [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08]),
    ('%', [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03]),
    ('=', [0, 0, 0x1f, 0, 0x1f, 0, 0]),
    ('+', [0, 0x04, 0x04, 0x1f, 0x04, 0x04, 0]),
    ('!', [0x04, 0x04, 0x04, 0x04, 0x04, 0, 0x04]),
    ('?', [0x0e, 0x11, 0x01, 0x02, 0x04, 0, 0x04]),
    ('#', [0x0a, 0x0a, 0x1f, 0x0a, 0x1f, 0x0a, 0x0a]),
    ('>', [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08]),
    ('&', [0x0c, 0x12, 0x14, 0x08, 0x15, 0x12, 0x0d]),
];

/// An RGB canvas.
#[derive(Debug, Clone)]
pub struct Canvas {
    /// The pixels.
    pub image: Image,
}

impl Canvas {
    /// A canvas filled with `rgb`.
    pub fn new(width: usize, height: usize, rgb: [u8; 3]) -> Self {
        Self {
            image: Image {
                height,
                width,
                pixels: rgb.repeat(width * height),
            },
        }
    }

    /// Copies `img` with its top-left corner at `(x, y)`, clipped to the canvas.
    pub fn blit(&mut self, img: &Image, x: usize, y: usize) {
        let w = self.image.width;
        for r in 0..img.height {
            let ty = y + r;
            if ty >= self.image.height {
                break;
            }
            let n = img.width.min(w.saturating_sub(x));
            let src = &img.pixels[r * img.width * 3..(r * img.width + n) * 3];
            let dst = (ty * w + x) * 3;
            self.image.pixels[dst..dst + n * 3].copy_from_slice(src);
        }
    }

    /// Fills the rectangle of `w` x `h` pixels at `(x, y)` with `rgb`, clipped to the canvas.
    pub fn fill(&mut self, x: usize, y: usize, w: usize, h: usize, rgb: [u8; 3]) {
        let (cw, ch) = (self.image.width, self.image.height);
        for py in y..(y + h).min(ch) {
            for px in x..(x + w).min(cw) {
                let o = (py * cw + px) * 3;
                self.image.pixels[o..o + 3].copy_from_slice(&rgb);
            }
        }
    }

    /// Draws `text` at `(x, y)` in `rgb`, `scale` pixels per font pixel.
    pub fn text(&mut self, text: &str, x: usize, y: usize, scale: usize, rgb: [u8; 3]) {
        let (w, h) = (self.image.width, self.image.height);
        for (i, ch) in text.chars().enumerate() {
            let ch = ch.to_ascii_uppercase();
            let Some((_, rows)) = GLYPHS.iter().find(|(c, _)| *c == ch) else {
                continue;
            };
            let gx = x + i * 6 * scale;
            for (ry, bits) in rows.iter().enumerate() {
                for cx in 0..5 {
                    if bits & (0x10 >> cx) == 0 {
                        continue;
                    }
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let (px, py) = (gx + cx * scale + dx, y + ry * scale + dy);
                            if px < w && py < h {
                                let o = (py * w + px) * 3;
                                self.image.pixels[o..o + 3].copy_from_slice(&rgb);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Writes the canvas as PNG.
    pub fn save_png(&self, path: &std::path::Path) -> crate::Result<()> {
        let buf = image::RgbImage::from_raw(
            self.image.width as u32,
            self.image.height as u32,
            self.image.pixels.clone(),
        )
        .expect("canvas size");
        buf.save_with_format(path, image::ImageFormat::Png)
            .map_err(|e| crate::DataError::field(path, "<png>", e.to_string()))
    }
}

/// A contact sheet: one row per `(caption, frames)`, frames side by side below the caption.
pub fn contact_sheet(rows: &[(String, Vec<Image>)], scale: usize) -> Canvas {
    let cell_w = rows
        .iter()
        .flat_map(|r| &r.1)
        .map(|i| i.width)
        .max()
        .unwrap_or(1);
    let cell_h = rows
        .iter()
        .flat_map(|r| &r.1)
        .map(|i| i.height)
        .max()
        .unwrap_or(1);
    let per_row = rows.iter().map(|r| r.1.len()).max().unwrap_or(1).max(1);
    let caption = 8 * scale + 6;
    let width = per_row * (cell_w + 2) + 2;
    let mut canvas = Canvas::new(width, rows.len() * (cell_h + caption + 4) + 2, [24, 24, 24]);
    for (r, (text, frames)) in rows.iter().enumerate() {
        let y = r * (cell_h + caption + 4) + 2;
        canvas.text(text, 4, y + 2, scale, [230, 230, 230]);
        for (c, f) in frames.iter().enumerate() {
            canvas.blit(f, 2 + c * (cell_w + 2), y + caption);
        }
    }
    canvas
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_sets_pixels_and_sheets_have_the_expected_size() {
        let mut c = Canvas::new(40, 10, [0, 0, 0]);
        c.text("I", 0, 0, 1, [255, 0, 0]);
        // 'I' row 0 = 0x0e: columns 1..=3 set.
        assert_eq!(&c.image.pixels[3..6], &[255, 0, 0]);
        assert_eq!(&c.image.pixels[0..3], &[0, 0, 0]);
        let frame = Image {
            height: 4,
            width: 5,
            pixels: vec![9; 60],
        };
        let s = contact_sheet(&[("a".into(), vec![frame.clone(), frame])], 1);
        assert_eq!(s.image.width, 2 * 7 + 2);
    }
}
