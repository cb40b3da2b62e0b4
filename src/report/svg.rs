//! A small SVG writer: elements appended to a string, attributes escaped, coordinates
//! rounded to 0.1 px so output is deterministic and compact. Plot-specific code lives in
//! [`super::plots`].

use std::fmt::Write as _;

/// An SVG document being written.
pub struct Svg {
    width: f64,
    height: f64,
    body: String,
}

/// One attribute value: a number (written with one decimal) or text (escaped).
pub enum Val<'a> {
    Num(f64),
    Text(&'a str),
}

impl From<f64> for Val<'_> {
    fn from(v: f64) -> Self {
        Val::Num(v)
    }
}

impl<'a> From<&'a str> for Val<'a> {
    fn from(v: &'a str) -> Self {
        Val::Text(v)
    }
}

impl<'a> From<&'a String> for Val<'a> {
    fn from(v: &'a String) -> Self {
        Val::Text(v)
    }
}

/// Horizontal text anchor.
#[derive(Clone, Copy)]
pub enum Anchor {
    Start,
    Middle,
    End,
}

impl Svg {
    pub fn new(width: f64, height: f64) -> Self {
        Svg { width, height, body: String::new() }
    }

    /// `<name a="v" …/>`, or `<name …>text</name>` when `text` is given.
    pub fn element(&mut self, name: &str, attrs: &[(&str, Val)], text: Option<&str>) {
        self.open(name, attrs);
        match text {
            Some(t) => {
                let _ = writeln!(self.body, ">{}</{name}>", escape(t));
            }
            None => self.body.push_str("/>\n"),
        }
    }

    fn open(&mut self, name: &str, attrs: &[(&str, Val)]) {
        self.body.push('<');
        self.body.push_str(name);
        for (key, val) in attrs {
            let _ = match val {
                Val::Num(v) => write!(self.body, " {key}=\"{}\"", num(*v)),
                Val::Text(t) => write!(self.body, " {key}=\"{}\"", escape(t)),
            };
        }
    }

    /// A filled rectangle; a non-empty `title` becomes its tooltip.
    pub fn rect(&mut self, (x, y, w, h): (f64, f64, f64, f64), fill: &str, class: &str, title: &str) {
        let attrs = [
            ("class", class.into()),
            ("x", x.into()),
            ("y", y.into()),
            ("width", w.into()),
            ("height", h.into()),
            ("fill", fill.into()),
        ];
        if title.is_empty() {
            self.element("rect", &attrs, None);
        } else {
            self.open("rect", &attrs);
            let _ = writeln!(self.body, "><title>{}</title></rect>", escape(title));
        }
    }

    /// An unfilled rectangle (a plot's frame).
    pub fn frame(&mut self, (x, y, w, h): (f64, f64, f64, f64), stroke: &str) {
        self.element(
            "rect",
            &[
                ("x", x.into()),
                ("y", y.into()),
                ("width", w.into()),
                ("height", h.into()),
                ("fill", "none".into()),
                ("stroke", stroke.into()),
            ],
            None,
        );
    }

    pub fn line(&mut self, (x1, y1): (f64, f64), (x2, y2): (f64, f64), stroke: &str, class: &str) {
        self.element(
            "line",
            &[
                ("class", class.into()),
                ("x1", x1.into()),
                ("y1", y1.into()),
                ("x2", x2.into()),
                ("y2", y2.into()),
                ("stroke", stroke.into()),
            ],
            None,
        );
    }

    /// A polyline through `points`; `dash` is an SVG dash array ("" for solid).
    pub fn polyline(&mut self, points: &[(f64, f64)], stroke: &str, width: f64, dash: &str, class: &str) {
        let pts: Vec<String> = points.iter().map(|(x, y)| format!("{},{}", num(*x), num(*y))).collect();
        let pts = pts.join(" ");
        let mut attrs = vec![
            ("class", Val::from(class)),
            ("points", Val::from(&pts)),
            ("fill", "none".into()),
            ("stroke", stroke.into()),
            ("stroke-width", width.into()),
        ];
        if !dash.is_empty() {
            attrs.push(("stroke-dasharray", dash.into()));
        }
        self.element("polyline", &attrs, None);
    }

    pub fn circle(&mut self, (cx, cy): (f64, f64), r: f64, fill: &str, class: &str) {
        self.element(
            "circle",
            &[("class", class.into()), ("cx", cx.into()), ("cy", cy.into()), ("r", r.into()), ("fill", fill.into())],
            None,
        );
    }

    pub fn text(&mut self, (x, y): (f64, f64), size: f64, anchor: Anchor, fill: &str, text: &str) {
        let anchor = match anchor {
            Anchor::Start => "start",
            Anchor::Middle => "middle",
            Anchor::End => "end",
        };
        self.element(
            "text",
            &[
                ("x", x.into()),
                ("y", y.into()),
                ("font-size", size.into()),
                ("text-anchor", anchor.into()),
                ("fill", fill.into()),
            ],
            Some(text),
        );
    }

    /// The finished document.
    pub fn finish(self) -> String {
        format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" \
             font-family=\"sans-serif\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n{}</svg>\n",
            self.body,
            w = num(self.width),
            h = num(self.height),
        )
    }
}

/// A number with at most one decimal, no trailing ".0", no "-0".
fn num(v: f64) -> String {
    let r = (v * 10.0).round() / 10.0;
    if r == 0.0 {
        "0".into()
    } else if r.fract() == 0.0 {
        format!("{r:.0}")
    } else {
        format!("{r:.1}")
    }
}

/// Escapes text for an XML attribute or element.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&apos;"),
            c => out.push(c),
        }
    }
    out
}

/// A sequential colour for `t` in [0, 1] (white → dark blue), and whether text on it
/// should be white.
pub fn blues(t: f64) -> (String, bool) {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    let (lo, hi) = ([247.0, 251.0, 255.0], [8.0, 48.0, 107.0]);
    let c: Vec<u8> = (0..3).map(|i| (lo[i] + (hi[i] - lo[i]) * t).round() as u8).collect();
    (format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2]), t > 0.55)
}

/// A qualitative colour for series `i` (Tableau 10).
pub fn series(i: usize) -> &'static str {
    const PALETTE: [&str; 10] =
        ["#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f", "#edc948", "#b07aa1", "#ff9da7", "#9c755f", "#bab0ac"];
    PALETTE[i % PALETTE.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_and_escaping() {
        assert_eq!(num(1.25), "1.3");
        assert_eq!(num(-0.01), "0");
        assert_eq!(num(12.0), "12");
        assert_eq!(escape("a<b & \"c\""), "a&lt;b &amp; &quot;c&quot;");
        let mut svg = Svg::new(10.0, 10.0);
        svg.text((1.0, 2.0), 8.0, Anchor::Middle, "black", "x < y");
        let doc = svg.finish();
        assert!(doc.contains(">x &lt; y</text>"), "{doc}");
        assert_eq!(blues(0.0).0, "#f7fbff");
        assert_eq!(blues(1.0).0, "#08306b");
    }
}
