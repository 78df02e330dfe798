
(function(){
"use strict";
var maps={};
function data(id){if(!maps[id]){maps[id]=JSON.parse(document.getElementById(id).textContent);}return maps[id];}
function voxelAt(id,x,y){
  var d=data(id),best=-1,bestD=Infinity,h=d.half;
  for(var k=0;k<d.px.length;k++){
    var dx=Math.abs(d.px[k]-x),dy=Math.abs(d.py[k]-y);
    if(dx<=h&&dy<=h){var dd=dx*dx+dy*dy;if(dd<bestD){bestD=dd;best=k;}}
  }
  if(best<0)return null;
  return {roi:d.roi[best],voxel:d.voxel[best],test_r:d.test_r[best],best_layer:d.best_layer[best]};
}
function describe(v){
  if(!v)return "";
  var r=(v.test_r===null)?"not fitted":"test r "+v.test_r.toFixed(3);
  return (v.roi||"no ROI")+" \u00b7 voxel "+v.voxel+" \u00b7 "+r+" \u00b7 best layer "+(v.best_layer||"\u2013");
}
function onMove(ev){
  var im=ev.currentTarget,rect=im.getBoundingClientRect();
  var x=(ev.clientX-rect.left)*im.naturalWidth/rect.width,y=(ev.clientY-rect.top)*im.naturalHeight/rect.height;
  var text=describe(voxelAt(im.getAttribute("data-voxels"),x,y));
  var tip=document.getElementById("p2v-tip"),out=document.getElementById(im.getAttribute("data-readout"));
  if(out)out.textContent=text;
  if(text){tip.textContent=text;tip.hidden=false;tip.style.left=(ev.clientX+14)+"px";tip.style.top=(ev.clientY+14)+"px";}
  else{tip.hidden=true;}
}
function onLeave(){document.getElementById("p2v-tip").hidden=true;}
function sortBy(th){
  var tbl=th.closest("table"),col=Array.prototype.indexOf.call(th.parentNode.children,th);
  var body=tbl.tBodies[0],rows=Array.prototype.slice.call(body.rows);
  var asc=th.getAttribute("data-order")!=="asc";
  Array.prototype.forEach.call(th.parentNode.children,function(h){h.removeAttribute("data-order");});
  th.setAttribute("data-order",asc?"asc":"desc");
  function key(r){var c=r.cells[col],v=c.getAttribute("data-value");
    if(v!==null){return v===""?(asc?Infinity:-Infinity):parseFloat(v);}return c.textContent;}
  rows.sort(function(a,b){var ka=key(a),kb=key(b);var o=(ka<kb)?-1:(ka>kb?1:0);return asc?o:-o;});
  rows.forEach(function(r){body.appendChild(r);});
}
window.p2v={voxelAt:voxelAt,describe:describe,sortBy:sortBy};
document.querySelectorAll("img[data-voxels]").forEach(function(im){
  im.addEventListener("mousemove",onMove);im.addEventListener("mouseleave",onLeave);});
document.querySelectorAll("table.sortable th").forEach(function(th){
  th.addEventListener("click",function(){sortBy(th);});});
})();
