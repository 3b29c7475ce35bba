//! The output streams an AEDAT 4.0 file declares in its IOHeader's `infoNode`.
//!
//! The `infoNode` is DV's configuration tree as XML:
//!
//! ```text
//! <dv version="2.0">
//!   <node name="outInfo" path="/outInfo/">
//!     <node name="0" path="/outInfo/0/">
//!       <attr key="originalOutputName" type="string">events</attr>
//!       <attr key="typeIdentifier" type="string">EVTS</attr>
//!       <node name="info" path="/outInfo/0/info/">
//!         <attr key="sizeX" type="int">346</attr>
//!         <attr key="sizeY" type="int">260</attr>
//!         <attr key="source" type="string">DAVIS346</attr>
//!       </node>
//!     </node>
//!   </node>
//! </dv>
//! ```
//!
//! The node name is the stream id that every packet header carries; `typeIdentifier` is the
//! FlatBuffers file identifier of its packets (`EVTS` events, `FRME` frames, `IMUS` IMU
//! samples, `TRIG` triggers, others for poses, bounding boxes...). The XML is parsed by
//! `roxmltree` with DTDs refused, so entity expansion cannot blow up a small header.

/// One output stream of the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StreamInfo {
    /// The id packet headers carry (the `outInfo/<id>/` node name).
    pub id: i32,
    /// `originalOutputName` (`events`, `frames`, `imu`, `triggers`...); the id as text where
    /// the writer left it out.
    pub name: String,
    /// `typeIdentifier`: the packets' FlatBuffers file identifier (`EVTS`, `FRME`, ...).
    pub type_identifier: String,
    /// `info/sizeX`, `info/sizeY` where stated as a positive integer (event and frame streams).
    pub width: Option<u32>,
    pub height: Option<u32>,
    /// `info/source`: the camera the stream comes from.
    pub source: Option<String>,
}

impl StreamInfo {
    pub fn is_events(&self) -> bool {
        self.type_identifier == "EVTS"
    }

    pub fn is_triggers(&self) -> bool {
        self.type_identifier == "TRIG"
    }
}

/// `id "name" TYPE WxH` for each stream, for error messages.
pub fn list(streams: &[StreamInfo]) -> String {
    if streams.is_empty() {
        return "none".to_string();
    }
    let items: Vec<String> = streams
        .iter()
        .map(|s| {
            let size = match (s.width, s.height) {
                (Some(w), Some(h)) => format!(" {w}x{h}"),
                _ => String::new(),
            };
            format!("{} {:?} {}{}", s.id, s.name, s.type_identifier, size)
        })
        .collect();
    items.join(", ")
}

/// Parses the `infoNode` XML into its streams, in document order.
pub fn parse(xml: &str) -> Result<Vec<StreamInfo>, String> {
    let opts = roxmltree::ParsingOptions {
        allow_dtd: false,
        ..roxmltree::ParsingOptions::default()
    };
    let doc = roxmltree::Document::parse_with_options(xml, opts).map_err(|e| e.to_string())?;
    let Some(out_info) = child_node(doc.root_element(), "outInfo") else {
        return Err("no outInfo node".to_string());
    };
    let mut streams: Vec<StreamInfo> = Vec::new();
    for node in out_info
        .children()
        .filter(|n| n.is_element() && n.has_tag_name("node"))
    {
        // Nodes whose name is not an integer are not streams (no packet can refer to them).
        let Some(id) = node
            .attribute("name")
            .and_then(|s| s.trim().parse::<i32>().ok())
        else {
            continue;
        };
        if streams.iter().any(|s| s.id == id) {
            return Err(format!("stream id {id} declared twice"));
        }
        let Some(type_identifier) = attr(node, "typeIdentifier") else {
            return Err(format!("stream {id} has no typeIdentifier"));
        };
        let info = child_node(node, "info");
        let size = |key: &str| {
            info.and_then(|i| attr(i, key))
                .and_then(|s| s.trim().parse::<u32>().ok())
                .filter(|&v| v > 0)
        };
        streams.push(StreamInfo {
            id,
            name: attr(node, "originalOutputName").unwrap_or_else(|| id.to_string()),
            type_identifier: type_identifier.trim().to_string(),
            width: size("sizeX"),
            height: size("sizeY"),
            source: info.and_then(|i| attr(i, "source")),
        });
    }
    Ok(streams)
}

fn child_node<'a, 'i>(
    parent: roxmltree::Node<'a, 'i>,
    name: &str,
) -> Option<roxmltree::Node<'a, 'i>> {
    parent
        .children()
        .find(|n| n.is_element() && n.has_tag_name("node") && n.attribute("name") == Some(name))
}

/// The text of the `<attr key="KEY">` child of `node`.
fn attr(node: roxmltree::Node<'_, '_>, key: &str) -> Option<String> {
    node.children()
        .find(|n| n.is_element() && n.has_tag_name("attr") && n.attribute("key") == Some(key))
        .map(|n| n.text().unwrap_or("").to_string())
}
