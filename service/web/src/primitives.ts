// Primitive CSV files (design.md section 7) into the body of `POST /objects/{id}/primitives`.
// Header: x,y,z,qx,qy,qz,qw,theta,a,b,c,d,stable_pose,grasp_type. A row with a stable pose
// names its table by index, and sends its plane [a, b, c, d] too when it has one, for the
// service to check that they agree (a row's plane was dropped unchecked); a row without a
// stable pose sends its plane alone.

import type { PrimitiveIn, Vec3, Vec4 } from "./api";

export const PRIMITIVE_COLUMNS = [
  "x", "y", "z", "qx", "qy", "qz", "qw", "theta",
  "a", "b", "c", "d", "stable_pose", "grasp_type",
] as const;

const NUMBER_COLUMNS = ["x", "y", "z", "qx", "qy", "qz", "qw", "theta"] as const;
const PLANE_COLUMNS = ["a", "b", "c", "d"] as const;

export class CsvError extends Error {
  constructor(message: string) {
    super(message);
    this.name = "CsvError";
  }
}

/** One CSV line into fields (RFC 4180 quoting: "a,b" and "" inside quotes). */
function splitLine(line: string, lineNo: number): string[] {
  const fields: string[] = [];
  let field = "";
  let quoted = false;
  for (let i = 0; i < line.length; i++) {
    const ch = line[i];
    if (quoted) {
      if (ch === '"' && line[i + 1] === '"') {
        field += '"';
        i++;
      } else if (ch === '"') {
        quoted = false;
      } else {
        field += ch;
      }
    } else if (ch === '"' && field === "") {
      quoted = true;
    } else if (ch === ",") {
      fields.push(field.trim());
      field = "";
    } else {
      field += ch;
    }
  }
  if (quoted) throw new CsvError(`line ${lineNo}: unterminated quoted field`);
  fields.push(field.trim());
  return fields;
}

function finite(text: string | undefined, column: string, lineNo: number): number {
  const value = text === undefined || text === "" ? NaN : Number(text);
  if (!Number.isFinite(value)) {
    throw new CsvError(`line ${lineNo}: ${column} must be a finite number, got '${text ?? ""}'`);
  }
  return value;
}

/** The primitives of a CSV, and the file line each came from (1-based). */
export interface CsvPrimitives {
  primitives: PrimitiveIn[];
  lines: number[];
}

export function parsePrimitivesCsv(text: string): CsvPrimitives {
  const lines = text.replace(/^\uFEFF/, "").split(/\r?\n/);
  const headerAt = lines.findIndex((line) => line.trim() !== "");
  if (headerAt < 0) throw new CsvError("the file is empty");
  const header = splitLine(lines[headerAt], headerAt + 1).map((h) => h.toLowerCase());
  const missing = [...NUMBER_COLUMNS, ...PLANE_COLUMNS, "stable_pose"].filter(
    (name) => !header.includes(name),
  );
  if (missing.length > 0) {
    throw new CsvError(
      `header lacks ${missing.join(", ")}; expected ${PRIMITIVE_COLUMNS.join(",")}`,
    );
  }
  const at = (name: string) => header.indexOf(name);
  const out: PrimitiveIn[] = [];
  const outLines: number[] = [];
  for (let i = headerAt + 1; i < lines.length; i++) {
    if (lines[i].trim() === "") continue;
    const lineNo = i + 1;
    const cells = splitLine(lines[i], lineNo);
    if (cells.length !== header.length) {
      throw new CsvError(`line ${lineNo}: ${cells.length} fields, the header has ${header.length}`);
    }
    const num = (name: string) => finite(cells[at(name)], name, lineNo);
    const primitive: PrimitiveIn = {
      position: [num("x"), num("y"), num("z")] as Vec3,
      quaternion: [num("qx"), num("qy"), num("qz"), num("qw")] as Vec4,
      spread: num("theta"),
    };
    const pose = cells[at("stable_pose")];
    if (pose !== "") {
      const index = Number(pose);
      if (!Number.isInteger(index) || index < 0) {
        throw new CsvError(`line ${lineNo}: stable_pose must be an index >= 0, got '${pose}'`);
      }
      primitive.stable_pose = index;
    }
    const planeGiven = PLANE_COLUMNS.some((name) => cells[at(name)].trim() !== "");
    if (pose === "" || planeGiven) {
      primitive.table_plane = [num("a"), num("b"), num("c"), num("d")] as Vec4;
    }
    const type = at("grasp_type") >= 0 ? cells[at("grasp_type")] : "";
    if (type) primitive.grasp_type = type;
    out.push(primitive);
    outLines.push(lineNo);
  }
  if (out.length === 0) throw new CsvError("the file has a header but no rows");
  return { primitives: out, lines: outLines };
}
