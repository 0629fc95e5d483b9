//! A minimal line chart drawn straight into pixels (axes, ticks, light grid, polylines,
//! markers), so the calibration PNG needs no font or plotting dependency. Without text the
//! meaning of each colour is written next to the PNG, in calibration.json.

use image::{Rgb, RgbImage};

const MARGIN: i64 = 40;
const TICKS: usize = 10;
const TICK_LEN: i64 = 6;
const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
const AXIS: Rgb<u8> = Rgb([40, 40, 40]);
const GRID: Rgb<u8> = Rgb([225, 225, 225]);

pub struct Series {
    pub color: Rgb<u8>,
    /// `(x, y)` in data units.
    pub points: Vec<(f64, f64)>,
    /// A point to mark with a filled square (the best threshold).
    pub marker: Option<(f64, f64)>,
}

pub struct LineChart {
    pub width: u32,
    pub height: u32,
    pub x_range: (f64, f64),
    pub y_range: (f64, f64),
    pub series: Vec<Series>,
}

struct Canvas {
    img: RgbImage,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: Rgb<u8>) {
        if x >= 0 && y >= 0 && (x as u32) < self.img.width() && (y as u32) < self.img.height() {
            self.img.put_pixel(x as u32, y as u32, c);
        }
    }

    fn square(&mut self, x: i64, y: i64, half: i64, c: Rgb<u8>) {
        for dy in -half..=half {
            for dx in -half..=half {
                self.put(x + dx, y + dy, c);
            }
        }
    }

    /// Bresenham, `half` pixels either side of the line.
    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), half: i64, c: Rgb<u8>) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.square(x, y, half, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }
}

impl LineChart {
    fn to_pixel(&self, (x, y): (f64, f64)) -> (i64, i64) {
        let span = |(a, b): (f64, f64)| if b > a { b - a } else { 1.0 };
        let (w, h) = (i64::from(self.width) - 2 * MARGIN, i64::from(self.height) - 2 * MARGIN);
        let px = MARGIN + ((x - self.x_range.0) / span(self.x_range) * w as f64).round() as i64;
        let py =
            i64::from(self.height) - MARGIN - ((y - self.y_range.0) / span(self.y_range) * h as f64).round() as i64;
        (px, py)
    }

    pub fn render(&self) -> RgbImage {
        let mut c = Canvas { img: RgbImage::from_pixel(self.width, self.height, BACKGROUND) };
        let (left, bottom) = (MARGIN, i64::from(self.height) - MARGIN);
        let (right, top) = (i64::from(self.width) - MARGIN, MARGIN);
        for i in 0..=TICKS {
            let f = i as f64 / TICKS as f64;
            let (x, _) = self.to_pixel((self.x_range.0 + f * (self.x_range.1 - self.x_range.0), self.y_range.0));
            let (_, y) = self.to_pixel((self.x_range.0, self.y_range.0 + f * (self.y_range.1 - self.y_range.0)));
            if i > 0 {
                c.line((x, bottom - 1), (x, top), 0, GRID);
                c.line((left + 1, y), (right, y), 0, GRID);
            }
            c.line((x, bottom), (x, bottom + TICK_LEN), 0, AXIS);
            c.line((left - TICK_LEN, y), (left, y), 0, AXIS);
        }
        c.line((left, bottom), (right, bottom), 0, AXIS);
        c.line((left, bottom), (left, top), 0, AXIS);
        for s in &self.series {
            let pts: Vec<(i64, i64)> =
                s.points.iter().filter(|p| p.0.is_finite() && p.1.is_finite()).map(|&p| self.to_pixel(p)).collect();
            for pair in pts.windows(2) {
                c.line(pair[0], pair[1], 1, s.color);
            }
            if let [only] = pts.as_slice() {
                c.square(only.0, only.1, 2, s.color);
            }
            if let Some(m) = s.marker.filter(|m| m.0.is_finite() && m.1.is_finite()) {
                let (x, y) = self.to_pixel(m);
                c.square(x, y, 4, s.color);
            }
        }
        c.img
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_axes_and_series_where_the_data_maps() {
        let red = Rgb([200, 0, 0]);
        let chart = LineChart {
            width: 200,
            height: 100,
            x_range: (0.0, 1.0),
            y_range: (0.0, 1.0),
            series: vec![Series { color: red, points: vec![(0.0, 0.0), (1.0, 1.0)], marker: Some((0.5, 0.5)) }],
        };
        let img = chart.render();
        assert_eq!(img.dimensions(), (200, 100));
        // The diagonal's ends and the marker at the centre of the plot area.
        assert_eq!(*img.get_pixel(40, 60), red);
        assert_eq!(*img.get_pixel(160, 40), red);
        assert_eq!(*img.get_pixel(100, 50), red);
        // The x axis away from the series.
        assert_eq!(*img.get_pixel(120, 60), AXIS);
        assert_eq!(*img.get_pixel(5, 5), BACKGROUND);
    }
}
