//! The layout tree: views and their splits, as a Rerun blueprint and as the rectangles the views
//! occupy in the viewer's window.

use re_sdk::blueprint::{
    Blueprint, BlueprintPanel, ContainerLike, Grid, Horizontal, SelectionPanel, Spatial2DView,
    Spatial3DView, Tabs, TimePanel, TimeSeriesView, Vertical,
};
use re_sdk_types::blueprint::components::{PanelState, PlayState};

/// What a view shows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Spatial3D,
    Spatial2D,
    TimeSeries,
}

/// What a screenshot of the view must contain for the view to count as filled.
#[derive(Clone, Debug, PartialEq)]
pub enum Expect {
    /// An image: most of the view differs from its background.
    Picture,
    /// Data drawn in this colour (a trajectory, a series, a point cloud) covers at least the given
    /// fraction of the view.
    Colour([u8; 3], f64),
    /// Data drawn in any of these colours covers at least the given fraction of the view
    /// together (series that overlap and hide each other).
    AnyColour(Vec<[u8; 3]>, f64),
}

#[derive(Clone, Debug)]
pub struct ViewSpec {
    pub name: String,
    pub kind: Kind,
    pub origin: String,
    /// Rerun entity-path queries (`+ path/**`, `- path`); `$origin` is the view's origin.
    pub contents: Vec<String>,
    pub expect: Expect,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    /// Side by side, widths in proportion to the shares.
    Horizontal,
    /// Stacked, heights in proportion to the shares.
    Vertical,
    /// A grid of this many columns, equal cells.
    Grid(u32),
    /// One child at a time (the first is shown); the tab labels are the children's names.
    Tabs,
}

#[derive(Clone, Debug)]
pub enum Node {
    View(ViewSpec),
    Container {
        split: Split,
        name: Option<String>,
        children: Vec<(f32, Node)>,
    },
}

/// A rectangle as fractions of the viewport: `[x0, y0, x1, y1]`.
pub type Rect = [f64; 4];

impl Node {
    pub fn view(name: &str, kind: Kind, origin: &str, contents: &[String], expect: Expect) -> Node {
        Node::View(ViewSpec {
            name: name.to_owned(),
            kind,
            origin: origin.to_owned(),
            contents: contents.to_vec(),
            expect,
        })
    }

    fn container(split: Split, children: Vec<(f32, Node)>) -> Node {
        Node::Container {
            split,
            name: None,
            children,
        }
    }

    /// Children side by side, `(share, child)`.
    pub fn row(children: Vec<(f32, Node)>) -> Node {
        Node::container(Split::Horizontal, children)
    }

    /// Children stacked, `(share, child)`.
    pub fn column(children: Vec<(f32, Node)>) -> Node {
        Node::container(Split::Vertical, children)
    }

    pub fn grid(columns: u32, children: Vec<Node>) -> Node {
        Node::container(
            Split::Grid(columns.max(1)),
            children.into_iter().map(|c| (1.0, c)).collect(),
        )
    }

    pub fn tabs(children: Vec<Node>) -> Node {
        Node::container(
            Split::Tabs,
            children.into_iter().map(|c| (1.0, c)).collect(),
        )
    }

    /// Names a container (its tab label when it is a tab).
    pub fn named(self, label: &str) -> Node {
        match self {
            Node::Container {
                split, children, ..
            } => Node::Container {
                split,
                name: Some(label.to_owned()),
                children,
            },
            view => view,
        }
    }

    fn to_container_like(&self) -> ContainerLike {
        match self {
            Node::View(v) => match v.kind {
                Kind::Spatial3D => Spatial3DView::new(&v.name)
                    .with_origin(v.origin.as_str())
                    .with_contents(v.contents.iter().cloned())
                    .into(),
                Kind::Spatial2D => Spatial2DView::new(&v.name)
                    .with_origin(v.origin.as_str())
                    .with_contents(v.contents.iter().cloned())
                    .into(),
                Kind::TimeSeries => TimeSeriesView::new(&v.name)
                    .with_origin(v.origin.as_str())
                    .with_contents(v.contents.iter().cloned())
                    .into(),
            },
            Node::Container {
                split,
                name,
                children,
            } => {
                let kids: Vec<ContainerLike> = children
                    .iter()
                    .map(|(_, c)| c.to_container_like())
                    .collect();
                let shares: Vec<f32> = children.iter().map(|(s, _)| *s).collect();
                let label = name.clone().unwrap_or_default();
                match split {
                    Split::Horizontal => Horizontal::new(kids)
                        .with_column_shares(shares)
                        .with_name(label)
                        .into(),
                    Split::Vertical => Vertical::new(kids)
                        .with_row_shares(shares)
                        .with_name(label)
                        .into(),
                    Split::Grid(c) => Grid::new(kids)
                        .with_grid_columns(*c)
                        .with_name(label)
                        .into(),
                    Split::Tabs => Tabs::new(kids).with_name(label).into(),
                }
            }
        }
    }

    /// The blueprint of this layout: no automatic views, the side panels hidden, the time panel
    /// collapsed to its scrubber on `timeline`, following the data to its end (so that a finished
    /// recording opens at its last frame, step or pair, where every view has data).
    pub fn blueprint(&self, timeline: &str) -> Blueprint {
        Blueprint::new(self.to_container_like())
            .with_auto_views(false)
            .with_auto_layout(false)
            .with_blueprint_panel(BlueprintPanel::from_state(PanelState::Hidden))
            .with_selection_panel(SelectionPanel::from_state(PanelState::Hidden))
            .with_time_panel(
                TimePanel::new()
                    .with_state(PanelState::Collapsed)
                    .with_timeline(timeline)
                    .with_play_state(PlayState::Following),
            )
    }

    /// Every view with the rectangle it occupies when this node fills `rect` (views of hidden tabs
    /// are left out).
    pub fn visible_views(&self, rect: Rect) -> Vec<(&ViewSpec, Rect)> {
        let mut out = Vec::new();
        self.collect(rect, &mut out);
        out
    }

    /// The layouts that show each hidden tab: for every tab container and every tab but its first,
    /// a copy of this layout with that tab moved to the front (the shown one), the others in order.
    /// With the layout itself they show every view at least once.
    pub fn tab_variants(&self) -> Vec<Node> {
        let mut sizes = Vec::new();
        self.tab_sizes(&mut sizes);
        let mut out = Vec::new();
        for (t, n) in sizes.into_iter().enumerate() {
            for k in 1..n {
                let mut v = self.clone();
                v.bring_forward(t, k, &mut 0);
                out.push(v);
            }
        }
        out
    }

    fn tab_sizes(&self, out: &mut Vec<usize>) {
        if let Node::Container {
            split, children, ..
        } = self
        {
            if *split == Split::Tabs {
                out.push(children.len());
            }
            for (_, c) in children {
                c.tab_sizes(out);
            }
        }
    }

    /// Moves tab `k` of the `target`-th tab container (depth first, as `tab_sizes` counts) to the
    /// front.
    fn bring_forward(&mut self, target: usize, k: usize, seen: &mut usize) {
        if let Node::Container {
            split, children, ..
        } = self
        {
            if *split == Split::Tabs {
                if *seen == target {
                    let tab = children.remove(k);
                    children.insert(0, tab);
                }
                *seen += 1;
            }
            for (_, c) in children.iter_mut() {
                c.bring_forward(target, k, seen);
            }
        }
    }

    /// Every view of the layout, hidden tabs included.
    pub fn all_views(&self) -> Vec<&ViewSpec> {
        match self {
            Node::View(v) => vec![v],
            Node::Container { children, .. } => {
                children.iter().flat_map(|(_, c)| c.all_views()).collect()
            }
        }
    }

    fn collect<'a>(&'a self, r: Rect, out: &mut Vec<(&'a ViewSpec, Rect)>) {
        let [x0, y0, x1, y1] = r;
        match self {
            Node::View(v) => out.push((v, r)),
            Node::Container {
                split, children, ..
            } => {
                let total: f64 = children.iter().map(|(s, _)| f64::from(*s)).sum();
                let mut at = 0.0;
                match split {
                    Split::Horizontal | Split::Vertical => {
                        for (s, c) in children {
                            let a = at / total;
                            at += f64::from(*s);
                            let b = at / total;
                            let sub = if *split == Split::Horizontal {
                                [x0 + a * (x1 - x0), y0, x0 + b * (x1 - x0), y1]
                            } else {
                                [x0, y0 + a * (y1 - y0), x1, y0 + b * (y1 - y0)]
                            };
                            c.collect(sub, out);
                        }
                    }
                    Split::Grid(cols) => {
                        let cols = *cols as usize;
                        let rows = children.len().div_ceil(cols).max(1);
                        let (w, h) = ((x1 - x0) / cols as f64, (y1 - y0) / rows as f64);
                        for (k, (_, c)) in children.iter().enumerate() {
                            let (i, j) = ((k % cols) as f64, (k / cols) as f64);
                            c.collect(
                                [
                                    x0 + i * w,
                                    y0 + j * h,
                                    x0 + (i + 1.0) * w,
                                    y0 + (j + 1.0) * h,
                                ],
                                out,
                            );
                        }
                    }
                    Split::Tabs => {
                        if let Some((_, first)) = children.first() {
                            first.collect(r, out);
                        }
                    }
                }
            }
        }
    }
}

/// Entity-path queries: `+ path` for each path (with `/**` appended when `subtree`).
pub fn include(paths: &[String], subtree: bool) -> Vec<String> {
    paths
        .iter()
        .map(|p| {
            if subtree {
                format!("+ {p}/**")
            } else {
                format!("+ {p}")
            }
        })
        .collect()
}
