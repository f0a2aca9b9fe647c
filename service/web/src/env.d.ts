// esbuild bundles the stylesheet imported by main.ts; TypeScript only needs to know it exists.
declare module "*.css";
