// gripforce: the stand that holds the tweezers at a fixed pose relative to the camera.
//
// The camera stands on the deck at the rear, fixed by a 1/4"-20 screw from below
// (camera tripod thread). The tweezers hang tip-down from the post at the front,
// their camera side (marker, LED) facing the lens, so that the yellow marker lies
// on the optical axis at tool_distance in front of the camera screw.
//
// Coordinates = print orientation (mm): the stand lies on the bed at z = 0.
//   origin: under the camera screw axis; x: along the optical axis towards the tool
//   (the camera looks along +x); y: left/right as the camera sees it; z: up.
// The tweezers' parameters come from tweezers.scad (included below), so the post
// always matches the tool: override them here with -D as for tweezers.scad.
// Nothing needs support: the 1/4" screw head recess has a conical roof (42 degrees from vertical),
// the horizontal M3 holes in the post are teardrops.

gripforce_library = true;  // include the tweezers' parameters and modules only
include <tweezers.scad>

/* [Camera] */
// 1/4"-20 camera screw: nominal diameter (6.35 mm) and diametral clearance
camera_screw_d = 6.35; // [6:0.05:7]
camera_screw_clearance = 0.3; // [0:0.05:1]
// Recess for the screw head under the deck (a 1/4" camera screw's head or D-ring)
camera_screw_head_d = 14; // [8:0.5:30]
// Material the screw passes through above the head recess (screw length - thread depth)
camera_plate_t = 5; // [2:0.5:15]
// Height of the camera deck (the camera's base plane)
deck_h = 16; // [5:0.5:60]
// Length of the deck along x, centred on the screw
deck_len = 50; // [20:1:200]
// Height of the lens's optical axis above the camera's base plane (measure your camera)
lens_axis_height = 38; // [10:0.5:150]

/* [Tool pose] */
// Distance along the optical axis from the camera screw to the marker (camera-side face)
tool_distance = 150; // [40:1:600]
// Sideways offset of the marker from the optical axis (+y appears to the left in the image)
tool_offset_y = 0; // [-50:0.5:50]
// Free space between the tool tip and the base
tip_clearance = 5; // [1:0.5:50]

/* [Base and post] */
// Base beam: width (y) and thickness
base_w = 30; // [15:1:100]
base_t = 8; // [3:0.5:30]
// Post: thickness along x (the M3 screws pass through it)
post_t = 12; // [5:0.5:40]
// Buttresses behind the post, at its two sides: length along x (0: none) and height
rib_len = 20; // [0:1:100]
rib_h = 70; // [0:1:300]
// Thickness (y) of each buttress
rib_w = 8; // [2:0.5:50]
// Printer bed (x, y) the stand must fit on, lying flat
bed_size = [250, 210];

/* [Preview] */
// Show the tweezers at their pose and a camera outline (preview; an STL export then holds
// the stand and tool as one body, with show_hardware = true also the sensors, marker, LED)
show_tool = false;
// With show_tool: also show a camera outline (120 x 70 x 90 mm body, 65 mm lens)
show_camera = true;

/* [Hidden] */
camera_hole_d = camera_screw_d + camera_screw_clearance;
axis_z = deck_h + lens_axis_height;      // optical axis height above the bed
tool_face_x = tool_distance;             // camera-side face of the tool
post_x = tool_distance + body_height;    // front face of the post (tool's bottom face)
tool_rear_z = axis_z + pad_x;            // tool hangs tip-down: its rear end is at the top
tool_tip_z = tool_rear_z - body_length;
post_top = tool_rear_z;
stand_x0 = -deck_len / 2;
stand_x1 = post_x + post_t + rib_len;
cone_h = 1.1 * (camera_screw_head_d - camera_hole_d) / 2;  // roof of the head recess, 42 deg from vertical
head_recess_h = deck_h - camera_plate_t;             // floor to the top of the conical roof
m3_screw_len = post_t + body_height - nut_depth;     // grip length for the M3 screws

echo(str("stand: optical axis at z=", axis_z, ", tool rear at z=", tool_rear_z,
         ", tip at z=", tool_tip_z, ", footprint ", stand_x1 - stand_x0, " x ", base_w,
         ", M3 screw length ~", m3_screw_len, " mm"));

assert(camera_hole_d >= camera_screw_d && camera_screw_clearance < 1,
       str("camera_screw_clearance must be in [0, 1) mm, got ", camera_screw_clearance));
assert(camera_screw_head_d >= camera_hole_d + 2,
       str("camera_screw_head_d must be >= the screw hole + 2 = ", camera_hole_d + 2,
           ", got ", camera_screw_head_d));
assert(camera_screw_head_d + 2 * min_wall <= min(base_w, deck_len),
       str("the screw head recess (", camera_screw_head_d, " mm) + 2*min_wall must fit in base_w and deck_len"));
assert(camera_plate_t >= min_wall,
       str("camera_plate_t must be >= min_wall (", min_wall, "), got ", camera_plate_t));
assert(head_recess_h >= cone_h + 3,
       str("deck_h must leave >= 3 mm of head recess below the conical roof: deck_h >= ",
           camera_plate_t + cone_h + 3, ", got ", deck_h));
assert(deck_h >= base_t, str("deck_h must be >= base_t (", base_t, "), got ", deck_h));
assert(tool_distance - deck_len / 2 >= 0,
       str("tool_distance must be >= deck_len/2 (the tool in front of the deck), got ", tool_distance));
assert(tool_tip_z >= base_t + tip_clearance,
       str("the tool tip must clear the base: lens_axis_height + deck_h + pad_x - body_length >= ",
           base_t + tip_clearance, " (got ", tool_tip_z, "); raise deck_h or lens_axis_height"));
assert(abs(tool_offset_y) + max(mount_hole_d, led_lead_hole_d + 1) / 2 + min_wall <= base_w / 2,
       str("tool_offset_y must keep the mount holes inside the post: |tool_offset_y| <= ",
           base_w / 2 - max(mount_hole_d, led_lead_hole_d + 1) / 2 - min_wall, ", got ", tool_offset_y));
assert(post_t >= 2 * min_wall + mount_hole_d,
       str("post_t must be >= ", 2 * min_wall + mount_hole_d, ", got ", post_t));
assert(rib_len == 0 || (rib_h > base_t && rib_h <= post_top),
       str("rib_h must be in (base_t, post height ", post_top, "], got ", rib_h));
assert(rib_len == 0 || abs(tool_offset_y) + (led_lead_hole_d + 1) / 2 + min_wall <= base_w / 2 - rib_w,
       str("rib_w must leave the LED wire passage free between the buttresses: rib_w <= ",
           base_w / 2 - abs(tool_offset_y) - (led_lead_hole_d + 1) / 2 - min_wall, ", got ", rib_w));
assert(stand_x1 - stand_x0 <= bed_size[0] && base_w <= bed_size[1],
       str("the stand (", stand_x1 - stand_x0, " x ", base_w, " mm) does not fit the bed ",
           bed_size, "; reduce tool_distance or enlarge bed_size"));

module teardrop_y(d, h) {
  // a hole along x through a vertical wall, with a 45 degree roof (prints without support)
  rotate([0, 90, 0]) rotate([0, 0, 90]) linear_extrude(height = h) {
    circle(d = d, $fn = facets);
    rotate(45) square(d / 2);
  }
}

module stand() {
  difference() {
    union() {
      // base beam
      translate([stand_x0, -base_w / 2, 0]) cube([stand_x1 - stand_x0, base_w, base_t]);
      // camera deck
      translate([stand_x0, -base_w / 2, 0]) cube([deck_len, base_w, deck_h]);
      // post: from the base up to the tool's rear end, behind the tool's mount
      translate([post_x, -base_w / 2, 0]) cube([post_t, base_w, post_top]);
      // two buttresses behind the post, flush with its sides (sloped faces look up: no
      // overhang); the wires leave the post between them
      if (rib_len > 0)
        for (y = [-base_w / 2 + rib_w, base_w / 2])
          translate([post_x + post_t - eps, y, 0]) rotate([90, 0, 0])
            linear_extrude(height = rib_w)
              polygon([[0, 0], [rib_len + eps, 0], [rib_len + eps, base_t], [0, rib_h]]);
    }
    // 1/4"-20 camera screw: through hole, head recess from below with a conical roof
    translate([0, 0, -1]) cylinder(h = deck_h + 2, d = camera_hole_d, $fn = facets);
    // head recess: a cylinder with a conical roof that runs on to a point inside the hole
    rotate_extrude($fn = facets)
      polygon([[0, -1], [camera_screw_head_d / 2, -1], [camera_screw_head_d / 2, head_recess_h - cone_h],
               [0.05, head_recess_h - cone_h + 1.1 * (camera_screw_head_d / 2 - 0.05)],
               [0, head_recess_h - cone_h + 1.1 * (camera_screw_head_d / 2 - 0.05)]]);
    // M3 holes for the tool's mount (tool is tip-down: its x runs down from tool_rear_z)
    for (mx = [mount_hole_x, mount_hole_x2])
      translate([post_x - 1, tool_offset_y, tool_rear_z - mx]) teardrop_y(mount_hole_d, post_t + 2);
    // passage for the LED leads, which leave the tool through its bottom face
    translate([post_x - 1, tool_offset_y, tool_rear_z - led_x]) teardrop_y(led_lead_hole_d + 1, post_t + 2);
  }
}

// The tool at its pose: tool x -> world -z (tip down), tool z -> world -x (camera side
// towards the camera), tool y -> world -y.
module tool_at_pose() {
  multmatrix([[0, 0, -1, post_x], [0, -1, 0, tool_offset_y], [-1, 0, 0, tool_rear_z], [0, 0, 0, 1]])
    children();
}

color("silver") stand();
if (show_tool) {
  tool_at_pose() { color("lightsteelblue") tweezers(); if (show_hardware) tweezers_hardware(); }
  // camera outline: a body of 120 x 70 x 90 mm on the deck, lens along +x
  if (show_camera) {
    %translate([-35, -60, deck_h]) cube([70, 120, 90]);
    %translate([35, 0, axis_z]) rotate([0, 90, 0]) cylinder(h = 70, d = 65, $fn = 48);
  }
}
